"""``mocha export``: a training checkpoint's weights as one self-describing ``.safetensors`` file.

A training checkpoint (``OUT/checkpoints/best/`` or ``step_*/``) holds ``model.safetensors`` (weights and
the head's architecture config) and ``train_state.pt`` (optimizer state and the resolved training
config). Only the first ships, so the exported file copies its weights and metadata and adds what the
second knows and the first does not:

* ``mocha.train_config``: the fully resolved training config (JSON, what ``mocha train`` ran with);
* ``mocha.train_step``: the step the weights are from;
* ``mocha.data_command``: the command that made the training data, as given (``--data-command``);
* ``mocha.export.git``, ``mocha.export.git_dirty`` and, for a dirty tree, ``mocha.export.git_changes``
  (JSON list): the checkout at export time.

The training-time ``mocha.git`` and ``mocha.git_dirty`` stay as the trainer wrote them. A commit names
the code only if nothing was uncommitted, so the export refuses a checkout with changes (at export
time, or recorded at training time) unless ``allow_dirty``, and then records them. The output file
itself is not counted: re-exporting over a tracked weights file changes that file and nothing else.

>>> training_record({"mocha.config": "{}"}) is None  # a file with the architecture config only
True
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

from mocha_mvs.checkpoints import GitState, git_state, read_checkpoint
from mocha_mvs.errors import MochaInputError

__all__ = ["EXPORT_KEYS", "ExportResult", "export_checkpoint", "training_record"]

EXPORT_KEYS = ("mocha.train_config", "mocha.train_step", "mocha.data_command", "mocha.export.git",
               "mocha.export.git_dirty", "mocha.export.git_changes")


@dataclass(frozen=True)
class ExportResult:
    path: str
    head: str
    step: int
    git: GitState
    train_git_dirty: str  # the training checkpoint's own record: "true", "false" or "unknown" (older files)
    metadata: dict[str, str]


def _changes_besides(git: GitState, out: str) -> tuple[str, ...] | None:
    """The checkout's changes without the output file (a path relative to the top folder)."""
    if git.changes is None or git.toplevel is None:
        return git.changes
    rel = os.path.relpath(os.path.realpath(out), os.path.realpath(git.toplevel))
    return tuple(c for c in git.changes if os.path.normpath(c) != os.path.normpath(rel))


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike, *, data_command: str = "",
                      allow_dirty: bool = False, repo: str | os.PathLike | None = None) -> ExportResult:
    """Write the weights of the training checkpoint folder ``checkpoint`` to ``out`` with its training
    config and ``data_command`` in the metadata.

    Args:
        repo: the checkout whose state is checked and recorded (default: the one holding this package).
        allow_dirty: export even if the checkout has uncommitted changes (or the training checkpoint
            records that it had), and record them.

    Raises:
        MochaInputError: a dirty or unknown checkout without ``allow_dirty``, a bad output name, or not a
            training checkpoint (``mocha_mvs.engine.checkpoint.read_train_state``'s errors).
    """
    from safetensors.torch import save as st_save

    from mocha_mvs.engine.checkpoint import read_train_state
    from mocha_mvs.io.atomic import atomic_write_bytes

    out_s = os.fspath(out)
    if not out_s.endswith(".safetensors"):
        raise MochaInputError(f"{out_s}: the output must end in .safetensors")
    state, model_file = read_train_state(checkpoint)
    tensors, head, _, meta = read_checkpoint(model_file)
    git = git_state(repo)
    changes = _changes_besides(git, out_s)
    train_dirty = meta.get("mocha.git_dirty", "unknown")
    if not allow_dirty:
        if changes is None:
            raise MochaInputError(f"{git.toplevel or repo or 'this package'}: not a git checkout (or git failed), so "
                                  "the commit cannot name the code; pass --allow-dirty to export anyway")
        if changes:
            shown = ", ".join(changes[:5]) + (f", ... ({len(changes)} in all)" if len(changes) > 5 else "")
            raise MochaInputError(f"{git.toplevel}: uncommitted changes ({shown}); commit them, or pass "
                                  "--allow-dirty to export anyway and record them in the weights")
        if train_dirty == "true":
            raise MochaInputError(f"{model_file}: trained from a checkout with uncommitted changes (its "
                                  "mocha.git_dirty); pass --allow-dirty to export it anyway")
    export_dirty = "unknown" if changes is None else ("true" if changes else "false")
    extra = {
        "mocha.train_config": json.dumps(state["config"], sort_keys=True),
        "mocha.train_step": str(int(state["step"])),
        "mocha.data_command": data_command,
        "mocha.export.git": git.commit,
        "mocha.export.git_dirty": export_dirty,
    }
    if changes:
        extra["mocha.export.git_changes"] = json.dumps(list(changes))
    metadata = {k: v for k, v in meta.items() if k not in EXPORT_KEYS} | extra
    atomic_write_bytes(out_s, st_save({k: v.contiguous() for k, v in tensors.items()}, metadata=metadata))
    return ExportResult(out_s, head, int(state["step"]), git, train_dirty, metadata)


def training_record(metadata: dict[str, str]) -> dict | None:
    """The embedded training config and data command of an exported file's metadata (``None`` for a file
    that carries the architecture config only, as every training checkpoint and the files bundled
    before ``mocha export`` do)."""
    if "mocha.train_config" not in metadata:
        return None
    return {"train_config": json.loads(metadata["mocha.train_config"]),
            "train_step": int(metadata.get("mocha.train_step", "-1")),
            "data_command": metadata.get("mocha.data_command", "")}
