"""Checkpoints: one ``.safetensors`` file holding the weights and, in its metadata, the head's resolved
architecture config (JSON), the head name, a format version and provenance (git commit, whether the
checkout had uncommitted changes, torch version, source). The training config is not in a training
checkpoint's ``model.safetensors`` (it is in ``train_state.pt`` beside it); ``mocha export``
(:mod:`mocha_mvs.export`) adds it, with the command that made the data, to the exported weights.

Loading is strict: every model tensor must be present with its shape and nothing else may be in the
file, except keys matching the explicit allow-list :data:`IGNORABLE_MISSING` (BatchNorm step counters,
which no forward pass reads). Foreign ``.pth`` files (official releases) are opened only with
``torch.load(weights_only=True)``, never a full unpickle.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from dataclasses import dataclass

import torch

from mocha_mvs.errors import MochaFormatError, MochaInputError

__all__ = ["FORMAT_VERSION", "IGNORABLE_MISSING", "GitState", "git_state", "save_checkpoint", "read_checkpoint",
           "read_pth", "load_state_strict"]

FORMAT_VERSION = "1"

# Keys a checkpoint may lack without changing any output (the model keeps its initial value).
IGNORABLE_MISSING: tuple[str, ...] = (r"(^|\.)num_batches_tracked$",)


PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


@dataclass(frozen=True)
class GitState:
    """The checkout a checkpoint is written from: ``commit`` ("unknown" outside a git checkout), its
    top folder, and the paths ``git status`` lists (tracked changes and untracked files; ``None`` when
    git could not tell)."""

    commit: str
    toplevel: str | None
    changes: tuple[str, ...] | None

    @property
    def dirty(self) -> str:
        """"true", "false" or "unknown": the metadata's spelling."""
        if self.changes is None:
            return "unknown"
        return "true" if self.changes else "false"


def _git(args: list[str], cwd: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=10, cwd=cwd)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def git_state(repo: str | os.PathLike | None = None) -> GitState:
    """HEAD and the uncommitted changes of the checkout holding ``repo`` (default: this package's).

    A commit alone does not say which code ran: the stereo model of 2026-12-17 records a commit whose
    config was an older recipe than the one that trained it. So the changes are recorded too.
    """
    cwd = os.fspath(repo) if repo is not None else PACKAGE_DIR
    commit = _git(["rev-parse", "HEAD"], cwd)
    top = _git(["rev-parse", "--show-toplevel"], cwd)
    # -z: paths verbatim (no quoting); untracked files count, since an uncommitted new config can train a model.
    status = _git(["status", "--porcelain=v1", "-z", "--untracked-files=all"], cwd)
    if commit is None or top is None or status is None:
        return GitState("unknown" if commit is None else commit.strip(), None if top is None else top.strip(), None)
    changes, fields, i = [], status.split("\0"), 0
    while i < len(fields):
        entry = fields[i]
        i += 1
        if len(entry) < 4:
            continue
        changes.append(entry[3:])
        if entry[0] in "RC":  # a rename or copy is followed by its source path
            i += 1
    return GitState(commit.strip(), top.strip(), tuple(changes))


def save_checkpoint(path: str | os.PathLike, state: dict[str, torch.Tensor], head: str, config: dict,
                    source: str = "") -> None:
    """Write ``state`` and its resolved ``config`` (a plain dict) atomically as safetensors."""
    from safetensors.torch import save as st_save

    from mocha_mvs.io.atomic import atomic_write_bytes

    git = git_state()
    meta = {
        "mocha.format": FORMAT_VERSION,
        "mocha.head": head,
        "mocha.config": json.dumps(config, sort_keys=True),
        "mocha.git": git.commit,
        "mocha.git_dirty": git.dirty,
        "mocha.torch": torch.__version__,
        "mocha.source": source,
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    atomic_write_bytes(path, st_save(tensors, metadata=meta))


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], str, dict, dict]:
    """Read one of our checkpoints: ``(state, head, config_dict, metadata)``."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    p = os.fspath(path)
    if not os.path.isfile(p):
        raise MochaInputError(f"{p}: checkpoint not found")
    with open(p, "rb") as f:
        data = f.read()
    try:
        state = st_load(data)
        import safetensors

        with safetensors.safe_open(p, framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, ValueError, OSError) as e:
        hint = " (an official .pth? convert it first: mocha convert --from mocha-stereo)" \
            if p.endswith((".pth", ".pt", ".tar")) else ""
        raise MochaFormatError(p, f"not a safetensors checkpoint{hint}") from e
    if "mocha.config" not in meta or "mocha.head" not in meta:
        raise MochaFormatError(p, "safetensors file without a mocha config in its metadata (not written by mocha)")
    if meta.get("mocha.format") != FORMAT_VERSION:
        raise MochaFormatError(p, f"checkpoint format {meta.get('mocha.format')!r}, expected {FORMAT_VERSION!r}")
    try:
        config = json.loads(meta["mocha.config"])
    except json.JSONDecodeError as e:
        raise MochaFormatError(p, "the embedded config is not valid JSON") from e
    return state, meta["mocha.head"], config, meta


def read_pth(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a foreign PyTorch checkpoint with ``weights_only=True``; unwraps ``state_dict``/``model``."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise MochaInputError(f"{p}: checkpoint not found")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a corrupt/unsafe pickle
        raise MochaFormatError(p, f"cannot be read as a weights-only PyTorch checkpoint ({type(e).__name__})") from e
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
        raise MochaFormatError(p, "expected a state dict (name -> tensor)")
    return obj


def load_state_strict(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """``load_state_dict(strict=True)`` semantics with a readable one-line error and the allow-list."""
    expected = model.state_dict()
    unexpected = [k for k in state if k not in expected]
    if unexpected:
        raise MochaFormatError(source, f"unexpected tensor {unexpected[0]!r} ({len(unexpected)} in all) for this "
                                       "architecture")
    missing = [k for k in expected if k not in state and not any(re.search(p, k) for p in IGNORABLE_MISSING)]
    if missing:
        raise MochaFormatError(source, f"missing tensor {missing[0]!r} ({len(missing)} in all)")
    for k, v in state.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise MochaFormatError(source, f"tensor {k!r} has shape {tuple(v.shape)}, the config needs "
                                           f"{tuple(expected[k].shape)}")
    result = model.load_state_dict(state, strict=False)
    leftover = [k for k in result.missing_keys if not any(re.search(p, k) for p in IGNORABLE_MISSING)]
    if leftover or result.unexpected_keys:
        bad = leftover[:1] or result.unexpected_keys[:1]
        raise MochaFormatError(source, f"state dict does not match the model: {bad}")
