"""Bundled models, found by name: ``mocha_mvs.api.load_model("mvs-tiny-synth")``, ``load_model("stereo-tiny-synth")``.

The weights ship with the package under ``mocha_mvs/weights/{name}.safetensors`` (package data, each a
few MB). They are ordinary mocha checkpoints written by ``mocha train``: each embeds the head's
architecture config and the git commit, not the training config, which is committed as
``configs/zoo/*.yaml`` (the stereo file's recorded commit predates its recipe: docs/TRAINING.md, "What the
files record"). Weights exported from now on by ``mocha export`` (:mod:`mocha_mvs.export`) also embed the
training config and the data command. The commands are ``tools/train_zoo.sh``; the training log is
summarised in ``docs/TRAINING.md``. They were trained on ``mocha synth`` scenes only,
so they are small demonstration models, not the published MoCha-Stereo / IGEV-MVS weights (those run
through ``mocha convert``).

This module maps names to files only; :mod:`mocha_mvs.api` loads them (and depends on this one, not
the other way round).

>>> model_names()
['mvs-tiny-synth', 'stereo-tiny-synth']
>>> resolve("my.safetensors")
'my.safetensors'
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mocha_mvs.errors import MochaInputError

__all__ = ["ZooEntry", "ZOO", "WEIGHTS_DIR", "model_names", "weights_path", "resolve"]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


@dataclass(frozen=True)
class ZooEntry:
    """One bundled model: its head, the training config that made it and what it is for."""

    name: str
    head: str
    train_config: str
    about: str


ZOO: dict[str, ZooEntry] = {
    "mvs-tiny-synth": ZooEntry("mvs-tiny-synth", "mocha_mvs", "configs/zoo/mvs_tiny_synth.yaml",
                               "tiny MoCha-MVS (MCCV, ConvLSTM) trained on mocha synth scans"),
    "stereo-tiny-synth": ZooEntry("stereo-tiny-synth", "mocha_stereo", "configs/zoo/stereo_tiny_synth.yaml",
                                  "tiny MoCha-Stereo (MCCV with MCA v1.1) trained on mocha synth stereo pairs"),
}


def model_names() -> list[str]:
    """The names :func:`mocha_mvs.api.load_model` accepts besides paths."""
    return list(ZOO)


def weights_path(name: str) -> Path:
    """The bundled ``.safetensors`` file of ``name``; a one-line error if unknown or not installed."""
    if name not in ZOO:
        raise MochaInputError(f"unknown bundled model {name!r}; known: {', '.join(ZOO)}")
    path = WEIGHTS_DIR / f"{name}.safetensors"
    if not path.is_file():
        raise MochaInputError(f"{path}: the weights of bundled model {name!r} are missing from this install")
    return path


def resolve(name_or_path: str | os.PathLike) -> str:
    """A checkpoint path for a bundled model's name or an existing path (returned unchanged).

    An existing file wins over a name, so a local file called ``mvs-tiny-synth`` is still read as a file.
    """
    s = os.fspath(name_or_path)
    if s in ZOO and not os.path.exists(s):
        return os.fspath(weights_path(s))
    return s

