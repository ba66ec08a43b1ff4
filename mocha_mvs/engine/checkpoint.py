"""Training checkpoints: one folder per checkpoint, made visible by a single atomic rename.

``OUT/checkpoints/step_00001000/`` holds

* ``model.safetensors``: the weights with the head's resolved config (what ``mocha stereo`` /
  ``mocha mvs`` and :func:`mocha_mvs.api.load_model` read);
* ``train_state.pt``: step, epoch, optimizer, scheduler, GradScaler and RNG states, the best
  validation so far and the resolved training config, written with ``torch.save`` and read back with
  ``weights_only=True`` (plain containers and tensors only, never an arbitrary unpickle).

The folder is assembled under a hidden temporary name and renamed into place, so a run killed at any
moment (SIGKILL included) leaves either the whole checkpoint or none of it; stray temporary folders
are ignored and removed by the next save. The last ``keep_last`` are kept; ``best/`` is a copy of
the checkpoint with the best validation metric.
"""

from __future__ import annotations

import os
import random
import re
import shutil

import numpy as np
import torch

from mocha_mvs.errors import MochaFormatError, MochaInputError

__all__ = ["CKPT_DIRNAME", "STATE_FORMAT", "checkpoint_root", "list_checkpoints", "latest_checkpoint",
           "save_training_checkpoint", "update_best", "read_train_state", "rng_state", "set_rng_state"]

CKPT_DIRNAME = "checkpoints"
STATE_FORMAT = 1
_STEP_RE = re.compile(r"^step_(\d{8})$")
MODEL_FILE = "model.safetensors"
STATE_FILE = "train_state.pt"


def checkpoint_root(out_dir: str | os.PathLike) -> str:
    return os.path.join(os.fspath(out_dir), CKPT_DIRNAME)


def _complete(path: str) -> bool:
    return os.path.isfile(os.path.join(path, MODEL_FILE)) and os.path.isfile(os.path.join(path, STATE_FILE))


def list_checkpoints(out_dir: str | os.PathLike) -> list[tuple[int, str]]:
    """Complete ``step_*`` checkpoints of a run, oldest first, as ``(step, folder)``."""
    root = checkpoint_root(out_dir)
    if not os.path.isdir(root):
        return []
    found = []
    for name in os.listdir(root):
        m = _STEP_RE.match(name)
        if m and _complete(os.path.join(root, name)):
            found.append((int(m.group(1)), os.path.join(root, name)))
    return sorted(found)


def latest_checkpoint(out_dir: str | os.PathLike) -> str | None:
    ckpts = list_checkpoints(out_dir)
    return ckpts[-1][1] if ckpts else None


def rng_state() -> dict:
    """torch, CUDA, numpy and Python RNG states as plain containers (safe for ``weights_only``)."""
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global stream is what third-party code draws from
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))  # noqa: NPY002
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def _fresh_tmp(root: str, name: str) -> str:
    tmp = os.path.join(root, f".{name}.tmp-{os.getpid()}")
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    return tmp


def _remove_stale_tmp(root: str) -> None:
    for name in os.listdir(root):
        if name.startswith(".") and ".tmp-" in name:
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)


def _write_folder(root: str, name: str, model: torch.nn.Module, state: dict, source: str) -> str:
    from mocha_mvs.api import save_model
    from mocha_mvs.io.atomic import atomic_open

    tmp = _fresh_tmp(root, name)
    save_model(os.path.join(tmp, MODEL_FILE), model, source=source)
    with atomic_open(os.path.join(tmp, STATE_FILE), "wb") as f:
        torch.save(state, f)
    final = os.path.join(root, name)
    if os.path.isdir(final):  # only `best` is ever replaced: move the old one aside, then swap
        old = os.path.join(root, f".{name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    return final


def save_training_checkpoint(out_dir: str | os.PathLike, step: int, model: torch.nn.Module, state: dict,
                             keep_last: int) -> str:
    """Write ``step_{step:08d}/`` atomically and keep only the ``keep_last`` newest step folders.

    Args:
        model: the (unwrapped) head; it must have a ``config`` with a ``head`` name.
        state: the training state (see the module docstring); ``state["step"]`` must equal ``step``.
    """
    root = checkpoint_root(out_dir)
    os.makedirs(root, exist_ok=True)
    _remove_stale_tmp(root)
    path = _write_folder(root, f"step_{step:08d}", model, state, source=f"mocha train, step {step}")
    for _, old in list_checkpoints(out_dir)[: -max(1, keep_last)]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def update_best(out_dir: str | os.PathLike, model: torch.nn.Module, state: dict) -> str:
    """Replace ``best/`` with the current model and state (atomically)."""
    root = checkpoint_root(out_dir)
    os.makedirs(root, exist_ok=True)
    return _write_folder(root, "best", model, state, source=f"mocha train, best at step {state['step']}")


def read_train_state(path: str | os.PathLike) -> tuple[dict, str]:
    """Read a checkpoint folder (or its ``train_state.pt``): ``(state, model_file)``."""
    p = os.fspath(path)
    folder = os.path.dirname(p) if os.path.isfile(p) else p
    state_file, model_file = os.path.join(folder, STATE_FILE), os.path.join(folder, MODEL_FILE)
    if not os.path.isdir(folder):
        raise MochaInputError(f"{p}: checkpoint folder not found")
    if not os.path.isfile(state_file) or not os.path.isfile(model_file):
        raise MochaInputError(f"{folder}: not a training checkpoint (needs {MODEL_FILE} and {STATE_FILE})")
    try:
        state = torch.load(state_file, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a corrupt or unsafe pickle
        raise MochaFormatError(state_file, f"cannot be read as a training state ({type(e).__name__})") from e
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT or "config" not in state:
        raise MochaFormatError(state_file, f"not a mocha training state of format {STATE_FORMAT}")
    return state, model_file
