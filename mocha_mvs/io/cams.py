"""MVSNet camera files (``*_cam.txt``): reading, validation and writing.

Layout (see ``docs/CONVENTIONS.md``)::

    extrinsic
    r11 r12 r13 t1        <- cam_T_world: X_cam = R @ X_world + t, DTU units are mm
    r21 r22 r23 t2
    r31 r32 r33 t3
    0 0 0 1

    intrinsic
    fx 0 cx               <- K for the image size the file belongs to
    0 fy cy
    0 0 1

    <depth line>

The depth line comes in three variants that upstream codes tell apart silently (and sometimes
wrongly: IGEV-MVS reads the last token as ``depth_max``, so ``425.0 2.5`` becomes ``max = 2.5``).
Here the variant is always explicit: :class:`DepthLine` records which one was read, and callers can
demand one.
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass

import numpy as np

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_open

__all__ = ["DepthLine", "CamFile", "read_cam", "write_cam", "format_cam", "MVSNET_CAM_NUM_PLANES"]

# The planes a DEPTH_MIN DEPTH_INTERVAL line stands for (MVSNet's 192 over 425..~935 mm on DTU). It
# only turns such a line into a range; a network's own plane count is its config's (MVSConfig.num_depths).
MVSNET_CAM_NUM_PLANES = 192


class DepthLine(str, enum.Enum):
    """Which variant of the depth line a camera file carries."""

    NONE = "none"  # no depth line at all
    MIN_INTERVAL = "min_interval"  # "DEPTH_MIN DEPTH_INTERVAL"            (MVSNet DTU, "425.0 2.5")
    MIN_MAX = "min_max"  # "DEPTH_MIN DEPTH_MAX"                           (PatchmatchNet/IterMVS cams_1)
    MIN_INTERVAL_NUM_MAX = "min_interval_num_max"  # "MIN INTERVAL NUM MAX"  (MVSNet BlendedMVS / T&T)


@dataclass(frozen=True)
class CamFile:
    """The content of one camera file.

    Attributes:
        K: 3 x 3 float64 intrinsics, at the resolution of the image the file belongs to.
        cam_T_world: 4 x 4 float64 world-to-camera transform.
        depth_line: which depth-line variant was read.
        depth_min: nearest depth, or None without a depth line.
        depth_interval: plane spacing (MIN_INTERVAL and MIN_INTERVAL_NUM_MAX only).
        depth_num: number of planes (MIN_INTERVAL_NUM_MAX only).
        depth_max: farthest depth (MIN_MAX and MIN_INTERVAL_NUM_MAX only; see :meth:`depth_range`).
    """

    K: np.ndarray
    cam_T_world: np.ndarray
    depth_line: DepthLine = DepthLine.NONE
    depth_min: float | None = None
    depth_interval: float | None = None
    depth_num: int | None = None
    depth_max: float | None = None

    def depth_range(self, cam_num_planes: int = MVSNET_CAM_NUM_PLANES,
                    interval_scale: float = 1.0) -> tuple[float, float]:
        """(depth_min, depth_max) for any variant.

        For ``MIN_INTERVAL`` the far end is ``min + interval * interval_scale * (cam_num_planes - 1)``,
        the last of the ``cam_num_planes`` planes the line stands for (MVSNet: 192). MVSNet/CasMVSNet
        use ``interval_scale = 1.06`` on DTU (425 + 2.5 * 1.06 * 191 = 931.2 mm).
        """
        if self.depth_line == DepthLine.NONE or self.depth_min is None:
            raise MochaInputError("this camera file has no depth line, so it has no depth range")
        if self.depth_line == DepthLine.MIN_INTERVAL:
            assert self.depth_interval is not None
            return self.depth_min, self.depth_min + self.depth_interval * interval_scale * (cam_num_planes - 1)
        assert self.depth_max is not None
        return self.depth_min, self.depth_max

    @property
    def R(self) -> np.ndarray:
        """3 x 3 world-to-camera rotation."""
        return self.cam_T_world[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """3 translation of world-to-camera (the world origin in camera coordinates)."""
        return self.cam_T_world[:3, 3]

    @property
    def center_world(self) -> np.ndarray:
        """3 camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t


def _parse_numbers(path: str, lineno: int, text: str, count: int, what: str) -> list[float]:
    tokens = text.split()
    if len(tokens) != count:
        raise MochaFormatError(path, f"expected {count} numbers for {what}, got {len(tokens)}: {text.strip()!r}",
                               lineno)
    return _finite_floats(path, lineno, text, f"{count} numbers for {what}", f"in {what}")


def _finite_floats(path: str, lineno: int, text: str, expected: str, where: str) -> list[float]:
    """The line's tokens as floats; MochaFormatError (``expected ...`` / ``non-finite value {where}``) if not."""
    try:
        values = [float(tok) for tok in text.split()]
    except ValueError:
        raise MochaFormatError(path, f"expected {expected}, got {text.strip()!r}", lineno) from None
    if not all(np.isfinite(values)):
        raise MochaFormatError(path, f"non-finite value {where}: {text.strip()!r}", lineno)
    return values


def _parse_depth_line(path: str, lineno: int, text: str) -> dict:
    tokens = text.split()
    values = _finite_floats(path, lineno, text, "numbers on the depth line", "on the depth line")
    if len(values) == 2:
        lo, second = values
        # The two 2-token variants are told apart by the one rule that cannot fail on valid data:
        # a depth range needs max > min, a plane interval is far smaller than the nearest depth.
        if second > lo:
            out = dict(depth_line=DepthLine.MIN_MAX, depth_min=lo, depth_max=second)
        else:
            out = dict(depth_line=DepthLine.MIN_INTERVAL, depth_min=lo, depth_interval=second)
    elif len(values) == 4:
        lo, interval, num, hi = values
        if num != int(num) or num < 1:
            raise MochaFormatError(path, f"DEPTH_NUM must be a positive integer, got {tokens[2]!r}", lineno)
        out = dict(depth_line=DepthLine.MIN_INTERVAL_NUM_MAX, depth_min=lo, depth_interval=interval,
                   depth_num=int(num), depth_max=hi)
        if not hi > lo:
            raise MochaFormatError(path, f"DEPTH_MAX {hi} is not larger than DEPTH_MIN {lo}", lineno)
    else:
        raise MochaFormatError(
            path,
            "expected a depth line 'DEPTH_MIN DEPTH_INTERVAL', 'DEPTH_MIN DEPTH_MAX' or "
            f"'DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX', got {len(values)} numbers: {text.strip()!r}",
            lineno,
        )
    if out.get("depth_interval") is not None and not out["depth_interval"] > 0:
        raise MochaFormatError(path, f"DEPTH_INTERVAL must be positive, got {text.strip()!r}", lineno)
    if not out["depth_min"] > 0:
        raise MochaFormatError(path, f"DEPTH_MIN must be positive, got {text.strip()!r}", lineno)
    return out


def read_cam(path: str | os.PathLike, expect_depth_line: DepthLine | str | None = None,
             check_rotation: bool = True) -> CamFile:
    """Read and validate an MVSNet camera file.

    Args:
        path: the ``*_cam.txt`` file.
        expect_depth_line: if given, the variant the caller needs; another variant raises
            :class:`MochaFormatError` instead of being reinterpreted silently.
        check_rotation: require the extrinsic rotation to be orthonormal with det +1 (1e-3 tolerance,
            the files carry 6 decimals).

    Raises:
        MochaInputError: the file does not exist.
        MochaFormatError: anything malformed, with the file, the line and what was expected.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            raw = f.read()
    except FileNotFoundError:
        raise MochaInputError(f"{path}: camera file not found") from None
    except UnicodeDecodeError:
        raise MochaFormatError(path, "not a text file (expected an MVSNet *_cam.txt)") from None
    lines = raw.splitlines()
    # Index the non-blank lines but remember their 1-based line numbers for messages.
    content = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]

    def take(k: int, what: str) -> tuple[int, str]:
        if k >= len(content):
            last = content[-1][0] if content else 1
            raise MochaFormatError(path, f"file ends early: expected {what}", last)
        return content[k]

    def block(start: int, header: str, n: int, what: str) -> list:
        """The header line at content[start], then n rows of n numbers."""
        lineno, text = take(start, f"the header '{header}'")
        if text.strip().lower() != header:
            raise MochaFormatError(path, f"expected the header '{header}', got {text.strip()!r}", lineno)
        rows = []
        for r in range(n):
            lineno, text = take(start + 1 + r, f"row {r + 1} of {what}")
            rows.append(_parse_numbers(path, lineno, text, n, f"row {r + 1} of {what}"))
        return rows

    rows = block(0, "extrinsic", 4, "the 4x4 extrinsic matrix")
    cam_T_world = np.array(rows, dtype=np.float64)
    if not np.allclose(cam_T_world[3], [0, 0, 0, 1], atol=1e-6):
        raise MochaFormatError(path, f"the last extrinsic row must be '0 0 0 1', got {rows[3]}", content[4][0])
    if check_rotation:
        R = cam_T_world[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
            raise MochaFormatError(path, "the extrinsic rotation is not orthonormal with det +1 "
                                   "(is this a projection matrix or a camera-to-world pose?)", content[1][0])
    rows = block(5, "intrinsic", 3, "the 3x3 intrinsic matrix K")
    K = np.array(rows, dtype=np.float64)
    if not np.allclose(K[2], [0, 0, 1], atol=1e-6):
        raise MochaFormatError(path, f"the last row of K must be '0 0 1', got {rows[2]}", content[8][0])
    if abs(K[1, 0]) > 1e-6:
        raise MochaFormatError(path, f"K[1,0] must be 0, got {K[1, 0]}", content[7][0])
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise MochaFormatError(path, f"focal lengths must be positive, got fx={K[0, 0]} fy={K[1, 1]}", content[6][0])
    depth = dict(depth_line=DepthLine.NONE)
    if len(content) > 9:
        lineno, text = content[9]
        depth = _parse_depth_line(path, lineno, text)
        if len(content) > 10:
            raise MochaFormatError(path, f"unexpected content after the depth line: {content[10][1].strip()!r}",
                                   content[10][0])
    cam = CamFile(K=K, cam_T_world=cam_T_world, **depth)
    if expect_depth_line is not None:
        want = DepthLine(expect_depth_line)
        if cam.depth_line != want:
            hint = ""
            if want == DepthLine.MIN_MAX and cam.depth_line == DepthLine.MIN_INTERVAL:
                hint = (f" ('{cam.depth_min:g} {cam.depth_interval:g}' has its second number below the first, so "
                        "it is DEPTH_MIN DEPTH_INTERVAL: use the cams with a 'DEPTH_MIN DEPTH_MAX' line, e.g. cams_1/)")
            line = content[9][0] if len(content) > 9 else None
            raise MochaFormatError(path, f"expected a depth line of variant {want.value}, found "
                                   f"{cam.depth_line.value}{hint}", line)
    return cam


def format_cam(cam: CamFile) -> str:
    """The text of a camera file, with enough digits to round-trip float64 values to ~1e-9 relative."""

    def row(values) -> str:
        return " ".join(f"{v:.10g}" for v in values)

    out = ["extrinsic", *[row(r) for r in cam.cam_T_world], "", "intrinsic", *[row(r) for r in cam.K], ""]
    if cam.depth_line == DepthLine.MIN_INTERVAL:
        out.append(row([cam.depth_min, cam.depth_interval]))
    elif cam.depth_line == DepthLine.MIN_MAX:
        out.append(row([cam.depth_min, cam.depth_max]))
    elif cam.depth_line == DepthLine.MIN_INTERVAL_NUM_MAX:
        out.append(f"{cam.depth_min:.10g} {cam.depth_interval:.10g} {cam.depth_num:d} {cam.depth_max:.10g}")
    return "\n".join(out) + "\n"


def write_cam(path: str | os.PathLike, cam: CamFile) -> None:
    """Write ``cam`` atomically in the MVSNet format, keeping its depth-line variant."""
    if cam.depth_line == DepthLine.MIN_MAX and not (cam.depth_max or 0) > (cam.depth_min or 0):
        raise MochaInputError(f"{os.fspath(path)}: refusing to write depth_max <= depth_min "
                              f"({cam.depth_min}, {cam.depth_max})")
    with atomic_open(path, "w") as f:
        f.write(format_cam(cam))
