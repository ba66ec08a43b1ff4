"""Python API: ``load_model(path_or_name)`` returns a ready (eval-mode) model from a mocha checkpoint
or a bundled model's name (:mod:`mocha_mvs.zoo`), with the architecture taken from the checkpoint's
embedded config (no flags); ``save_model`` writes one. Running a model on files is
:mod:`mocha_mvs.inference` (``run_mvs``, ``run_stereo``).

Heads are looked up by the name stored in the checkpoint in :data:`HEADS`: ``name -> (module, config
class, builder)``; a new head adds its entry there.

>>> model = load_model("stereo-tiny-synth")
>>> model.config.head, model.training
('mocha_stereo', False)
"""

from __future__ import annotations

import importlib
import os

import torch

from mocha_mvs.checkpoints import load_state_strict, read_checkpoint
from mocha_mvs.config import config_from_dict, config_to_dict
from mocha_mvs.errors import MochaFormatError
from mocha_mvs.zoo import resolve

__all__ = ["HEADS", "load_model", "save_model"]

HEADS: dict[str, tuple[str, str, str]] = {
    "mocha_stereo": ("mocha_mvs.stereo", "StereoConfig", "build_stereo"),
    "mocha_mvs": ("mocha_mvs.mvs", "MVSConfig", "build_mvs"),
}


def _head(name: str, source: str):
    if name not in HEADS:
        raise MochaFormatError(source, f"checkpoint of head {name!r}; known heads: {', '.join(HEADS)}")
    mod, cfg_cls, builder = HEADS[name]
    m = importlib.import_module(mod)
    return getattr(m, cfg_cls), getattr(m, builder)


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu", expect_head: str | None = None,
               overrides: list[str] | None = None):
    """Load a checkpoint written by :func:`save_model` (or ``mocha convert``).

    Args:
        path: ``.safetensors`` checkpoint, or the name of a bundled model (``mvs-tiny-synth``,
            ``stereo-tiny-synth``; see :mod:`mocha_mvs.zoo`).
        device: where to put the model.
        expect_head: raise a one-line error if the checkpoint is of another head.
        overrides: ``key=value`` changes of non-architectural settings (e.g. ``iters=32``).

    Returns:
        the model in eval mode; ``model.config`` is its resolved config.
    """
    from mocha_mvs.config import apply_overrides

    source = resolve(path)  # a bundled model's name (mocha_mvs.zoo) or a path
    state, head, cfg_dict, _ = read_checkpoint(source)
    if expect_head is not None and head != expect_head:
        raise MochaFormatError(source, f"is a {head!r} checkpoint, expected {expect_head!r}")
    cfg_cls, build = _head(head, source)
    config = config_from_dict(cfg_cls, cfg_dict, source + " (embedded config)")
    config = apply_overrides(cfg_cls, config, overrides)
    model = build(config)
    load_state_strict(model, state, source)
    return model.to(device).eval()


def save_model(path: str | os.PathLike, model: torch.nn.Module, source: str = "") -> None:
    """Save a model that has a ``config`` attribute (its head name is ``config.head``)."""
    from mocha_mvs.checkpoints import save_checkpoint

    cfg = model.config
    save_checkpoint(path, model.state_dict(), cfg.head, config_to_dict(cfg), source)
