"""Camera trajectory files (``.log``), the camera file of a Tanks and Temples submission.

The format is the Redwood trajectory log (redwood-data.org/indoor/fileformat.html), which the Tanks
and Temples toolbox reads and its leaderboard asks for beside each ``{Scene}.ply``. One entry of five
lines per camera, no blank lines between entries::

    0 0 0                 <- metadata: three integers (here: view id, view id, 0)
    r11 r12 r13 tx        <- 4 x 4 camera-to-world: X_world = T @ X_cam
    r21 r22 r23 ty
    r31 r32 r33 tz
    0 0 0 1

The matrix is the inverse of the MVSNet cam file's extrinsic (world-to-camera, docs/CONVENTIONS.md),
so it is named ``world_T_cam`` here. The toolbox's own converters (``convert_to_logfile.py``) write one
entry for every image of the scene, in the order of its sorted image list: ``k k 0`` and the pose for
image ``k`` when it has one, ``k -1 0`` and the identity when it has none. Its reader takes the entries
by position, not by metadata, so a log that leaves an image out shifts every later camera onto the
wrong image without any error: :func:`entries_for_images` writes the full list. For the
MVSNet-preprocessed scenes ``k`` is the view id of ``{k:08d}.jpg``.

>>> import numpy as np
>>> text = format_trajectory_log([LogEntry(metadata=(3, 3, 0), world_T_cam=np.eye(4))])
>>> text.splitlines()[0], len(text.splitlines())
('3 3 0', 5)
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_open

__all__ = ["LogEntry", "read_trajectory_log", "write_trajectory_log", "format_trajectory_log", "entries_from_cams",
           "entries_for_images", "NO_POSE"]

# The toolbox's metadata for an image without a pose is ``k -1 0``; the -1 is this.
NO_POSE = -1


@dataclass(frozen=True, kw_only=True)
class LogEntry:
    """One camera of a trajectory log: three metadata integers and its 4 x 4 camera-to-world pose."""

    metadata: tuple[int, int, int]
    world_T_cam: np.ndarray


def entries_from_cams(cam_T_world: dict[int, np.ndarray]) -> list[LogEntry]:
    """The log entries of views ``{view id: 4 x 4 world-to-camera}``, in view order (metadata ``v v 0``).

    Only the views given: for a scene's ``.log`` use :func:`entries_for_images`, which also covers the
    images without a pose.
    """
    return [LogEntry(metadata=(v, v, 0), world_T_cam=np.linalg.inv(np.asarray(T, dtype=np.float64)))
            for v, T in sorted(cam_T_world.items())]


def entries_for_images(num_images: int, cam_T_world: dict[int, np.ndarray]) -> list[LogEntry]:
    """One entry per image ``0 .. num_images - 1``, as the toolbox writes a scene's log: ``k k 0`` and the
    camera-to-world pose where ``cam_T_world`` has image ``k``, else ``k -1 0`` and the identity.

    >>> [e.metadata for e in entries_for_images(3, {0: np.eye(4), 2: np.eye(4)})]
    [(0, 0, 0), (1, -1, 0), (2, 2, 0)]

    Raises:
        ValueError: a pose for an image outside ``0 .. num_images - 1``.
    """
    outside = sorted(v for v in cam_T_world if not 0 <= v < num_images)
    if outside:
        raise ValueError(f"poses for images {outside}, outside 0 .. {num_images - 1}")
    posed = {e.metadata[0]: e for e in entries_from_cams(cam_T_world)}
    return [posed.get(k, LogEntry(metadata=(k, NO_POSE, 0), world_T_cam=np.eye(4))) for k in range(num_images)]


def format_trajectory_log(entries: list[LogEntry]) -> str:
    """The text of a ``.log`` file; 12 decimals keep a float64 pose to ~1e-12 absolute."""
    lines = []
    for e in entries:
        T = np.asarray(e.world_T_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"a log entry needs a 4 x 4 matrix, got shape {T.shape}")
        lines.append(" ".join(str(int(m)) for m in e.metadata))
        lines += [" ".join(f"{v:.12f}" for v in row) for row in T]
    return "\n".join(lines) + "\n"


def write_trajectory_log(path: str | os.PathLike, entries: list[LogEntry]) -> None:
    """Write ``entries`` to ``path`` atomically."""
    text = format_trajectory_log(entries)
    with atomic_open(path, "w") as f:
        f.write(text)


def read_trajectory_log(path: str | os.PathLike) -> list[LogEntry]:
    """Read and check a ``.log`` file (five lines per entry: 3 integers, then 4 rows of 4 numbers).

    Raises:
        MochaInputError: the file does not exist.
        MochaFormatError: anything else, with the file and the line.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            raw = f.read().splitlines()
    except FileNotFoundError:
        raise MochaInputError(f"{path}: trajectory log not found") from None
    lines = [(i + 1, ln) for i, ln in enumerate(raw) if ln.strip()]
    if len(lines) % 5:
        raise MochaFormatError(path, f"expected 5 lines per camera, got {len(lines)} non-blank lines")
    out = []
    for k in range(0, len(lines), 5):
        lineno, text = lines[k]
        try:
            meta = tuple(int(t) for t in text.split())
        except ValueError:
            raise MochaFormatError(path, f"expected 3 integers of metadata, got {text.strip()!r}", lineno) from None
        if len(meta) != 3:
            raise MochaFormatError(path, f"expected 3 integers of metadata, got {text.strip()!r}", lineno)
        rows = []
        for lineno, text in lines[k + 1:k + 5]:
            try:
                row = [float(t) for t in text.split()]
            except ValueError:
                raise MochaFormatError(path, f"expected 4 numbers of a matrix row, got {text.strip()!r}",
                                       lineno) from None
            if len(row) != 4 or not np.all(np.isfinite(row)):
                raise MochaFormatError(path, f"expected 4 finite numbers of a matrix row, got {text.strip()!r}",
                                       lineno)
            rows.append(row)
        out.append(LogEntry(metadata=meta, world_T_cam=np.array(rows)))
    return out
