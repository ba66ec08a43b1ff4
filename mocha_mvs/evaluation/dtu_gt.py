"""The DTU evaluation ground truth: STL points, observability mask and ground plane, read and checked.

Layout under the DTU root (``SampleSet/MVS Data``, or what ``mocha synth`` writes), as the official
``PointCompareMain.m`` reads it::

    Points/stl/stl{scan:03d}_total.ply   STL points (zero-padded scan number)
    ObsMask/ObsMask{scan}_10.mat         ObsMask: logical X x Y x Z, indexed [x, y, z]
                                         BB: 2 x 3 double, row 1 = min corner, row 2 = max corner
                                         Res: 1 x 1 double, the voxel size (mm)
    ObsMask/Plane{scan}.mat              P: 4 x 1 double; an STL point q counts iff P' * [q; 1] > 0

The mask and plane names are not zero-padded. Voxel i (1-based) of the mask has its centre at
``BB(1,:) + (i - 1) * Res``. ``Margin = 10`` is only part of the file name.
"""

from __future__ import annotations

import functools
import os
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mocha_mvs.errors import MochaFormatError, MochaInputError

__all__ = [
    "DTUGroundTruth",
    "check_points",
    "ground_truth_paths",
    "load_dtu_ground_truth",
    "read_mat",
    "read_obs_mask",
    "read_plane",
]

MARGIN = 10  # the "_10" of ObsMask{scan}_10.mat


@dataclass(frozen=True)
class DTUGroundTruth:
    """One scan's evaluation ground truth.

    Attributes:
        scan: the scan number.
        stl: M x 3 float64 STL points (mm; the PLY's floats widened, as MATLAB's plyread does).
        obs_mask: X x Y x Z bool, indexed [x, y, z] like MATLAB's ``ObsMask``.
        bb: 2 x 3 float64, row 0 = min corner, row 1 = max corner (never rounded to float32).
        res: the voxel size (mm).
        plane: (4,) float64, ``P``; STL point q counts for completeness iff ``plane[:3] @ q + plane[3] > 0``.
        stl_path, obs_mask_path, plane_path: the files read.
    """

    scan: int
    stl: np.ndarray
    obs_mask: np.ndarray
    bb: np.ndarray
    res: float
    plane: np.ndarray
    stl_path: Path
    obs_mask_path: Path
    plane_path: Path

    @functools.cached_property
    def stl_tree(self) -> cKDTree:
        """A kd-tree over ``stl``, built on first use and kept for further evaluations."""
        return cKDTree(self.stl)


def ground_truth_paths(dtu_root: str | os.PathLike, scan: int) -> tuple[Path, Path, Path]:
    """The (STL, ObsMask, Plane) files of ``scan`` under ``dtu_root``."""
    root = Path(dtu_root)
    return (root / "Points" / "stl" / f"stl{scan:03d}_total.ply",
            root / "ObsMask" / f"ObsMask{scan}_{MARGIN}.mat",
            root / "ObsMask" / f"Plane{scan}.mat")


def read_mat(path: str | os.PathLike, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Read the variables ``names`` from a MATLAB v5/v7 .mat file (scipy).

    Raises:
        MochaInputError: the file does not exist.
        MochaFormatError: unreadable (including v7.3 HDF5 files), or a variable is missing.
    """
    import scipy.io
    from scipy.io.matlab import MatReadError

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MochaInputError(f"{path}: file not found")
    try:
        mat = scipy.io.loadmat(path, variable_names=list(names))
    except NotImplementedError:
        raise MochaFormatError(path, "MATLAB v7.3 (HDF5) .mat files are not supported; re-save it with "
                                     "save(..., '-v7')") from None
    except (MatReadError, ValueError, TypeError, OSError, EOFError, zlib.error) as e:
        raise MochaFormatError(path, f"not a readable MATLAB .mat file ({type(e).__name__}: {e})") from None
    missing = [n for n in names if n not in mat]
    if missing:
        held = [w[0] for w in scipy.io.whosmat(path)]
        raise MochaFormatError(path, f"expected the variable(s) {', '.join(missing)}; the file holds "
                                     f"{', '.join(held) if held else 'no variables'}")
    return {n: mat[n] for n in names}


def read_obs_mask(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, float]:
    """Read ``ObsMask{scan}_10.mat``: (obs_mask X x Y x Z bool, bb 2 x 3 float64, res)."""
    path = os.fspath(path)
    mat = read_mat(path, ("ObsMask", "BB", "Res"))
    mask, bb, res = mat["ObsMask"], mat["BB"], mat["Res"]
    if mask.ndim != 3 or mask.dtype.kind not in "biuf" or mask.size == 0:
        raise MochaFormatError(path, f"ObsMask must be a non-empty 3-D logical array, got {mask.dtype} "
                                     f"of shape {mask.shape}")
    if bb.shape != (2, 3) or bb.dtype.kind not in "iuf" or not np.all(np.isfinite(bb)):
        raise MochaFormatError(path, f"BB must be a finite 2 x 3 double [min; max], got {bb.dtype} of shape {bb.shape}")
    bb = bb.astype(np.float64)
    if np.any(bb[1] < bb[0]):
        raise MochaFormatError(path, f"BB row 2 (max corner) lies below row 1 (min corner): {bb.tolist()}")
    if res.size != 1 or res.dtype.kind not in "iuf" or not np.isfinite(res).all() or float(res.ravel()[0]) <= 0:
        raise MochaFormatError(path, f"Res must be one positive number, got {res.dtype} of shape {res.shape}")
    return mask != 0, bb, float(res.ravel()[0])


def read_plane(path: str | os.PathLike) -> np.ndarray:
    """Read ``Plane{scan}.mat``: P as (4,) float64 (stored 4 x 1, as ``P' * [q; 1]`` needs)."""
    path = os.fspath(path)
    P = read_mat(path, ("P",))["P"]
    if P.shape != (4, 1) or P.dtype.kind not in "iuf" or not np.all(np.isfinite(P)):
        raise MochaFormatError(path, f"P must be a finite 4 x 1 double, got {P.dtype} of shape {P.shape}")
    return P[:, 0].astype(np.float64)


def check_points(xyz: np.ndarray, what: str) -> np.ndarray:
    """Return ``xyz`` as a C-contiguous N x 3 float32 or float64 array (other dtypes become float64;
    float32 stays float32, to be widened only where it is computed with) after checking that it is
    non-empty and finite.

    Raises:
        MochaInputError: naming ``what`` (a file name, or a description of the array).
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise MochaInputError(f"{what}: expected N x 3 points, got shape {xyz.shape}")
    if len(xyz) == 0:
        raise MochaInputError(f"{what}: the point cloud is empty")
    xyz = np.ascontiguousarray(xyz, dtype=xyz.dtype if xyz.dtype in (np.float32, np.float64) else np.float64)
    if not np.isfinite(xyz).all():
        bad = ~np.isfinite(xyz).all(axis=1)
        raise MochaInputError(f"{what}: {int(bad.sum())} of {len(xyz)} points have NaN or infinite coordinates "
                              f"(first at index {int(np.argmax(bad))})")
    return xyz


def load_dtu_ground_truth(dtu_root: str | os.PathLike, scan: int) -> DTUGroundTruth:
    """Read and check the STL points, ObsMask/BB/Res and plane of ``scan``.

    Raises:
        MochaInputError: a file is missing, or the STL cloud is empty or has NaN points.
        MochaFormatError: a file is unreadable or lacks the expected variables, shapes or types.
    """
    from mocha_mvs.io.ply import read_ply

    stl_path, mask_path, plane_path = ground_truth_paths(dtu_root, scan)
    missing = [str(p) for p in (stl_path, mask_path, plane_path) if not p.is_file()]
    if missing:
        raise MochaInputError(f"scan {scan}: ground-truth file(s) not found: {', '.join(missing)}")
    stl = check_points(read_ply(stl_path).xyz, str(stl_path)).astype(np.float64)
    obs_mask, bb, res = read_obs_mask(mask_path)
    plane = read_plane(plane_path)
    return DTUGroundTruth(scan=scan, stl=stl, obs_mask=obs_mask, bb=bb, res=res, plane=plane,
                          stl_path=stl_path, obs_mask_path=mask_path, plane_path=plane_path)
