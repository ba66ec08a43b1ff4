"""The official DTU point-cloud evaluation, exactly, and fast.

Reproduces ``PointCompareMain.m`` (with ``reducePts_haa.m``, ``MaxDistCP.m`` and, for meshes,
``MeshSupSamp``) and the statistics of ``ComputeStat_web.m``; the facts are in
``../shared/specs/dtu_evaluation.md``. Given the same visiting permutation the counts (reduced set,
points in the mask, above the plane) are MATLAB's, and the means, medians and variances agree to 1e-9
relative (what ``tests/test_eval_dtu.py`` asserts against Octave's numbers of the reference case).

API::

    from mocha_mvs.evaluation.dtu import evaluate_ply, evaluate_scan, load_dtu_ground_truth

    gt = load_dtu_ground_truth("MVS_Data", 1)      # DTUGroundTruth: stl, obs_mask, bb, res, plane
    r = evaluate_scan(xyz, gt)                      # xyz: N x 3 points (mm); seed 0
    r = evaluate_scan(xyz, gt, perm="perm.mat")     # replay a MATLAB randperm (variable p, 1-based)
    r = evaluate_ply("mvsnet001_l3.ply", gt, seed=3, return_distances=True)
    r.acc, r.comp, r.overall, r.n_data, r.n_stl     # mm, mm, mm, counts
    r.median_acc, r.var_acc, r.median_comp, r.var_comp, r.n_reduced, ...

* ``load_dtu_ground_truth(dtu_root, scan) -> DTUGroundTruth`` reads ``Points/stl/stl{scan:03d}_total.ply``,
  ``ObsMask/ObsMask{scan}_10.mat`` (ObsMask, BB, Res) and ``ObsMask/Plane{scan}.mat`` (P), checks
  them, and raises :class:`~mocha_mvs.errors.MochaInputError` (missing file, empty or NaN cloud) or
  :class:`~mocha_mvs.errors.MochaFormatError` (unreadable, missing variables, wrong shapes) naming
  the file.
* ``evaluate_scan(pred_xyz, gt, seed=0, perm=None, *, faces=None, workers=None, return_distances=False)
  -> ScanResult``. ``faces`` (F x 3) makes the input a mesh, upsampled by MeshSupSamp first.
  ``perm`` (a .mat/.npy path or an array, 1-based or 0-based) replays a visiting order; otherwise
  the order is ``numpy.random.default_rng(seed).permutation(N)``. ``return_distances`` keeps the
  per-point arrays of MATLAB's ``BaseEval`` (reduced points, Ddata, DataInMask, Dstl,
  StlAbovePlane) on the result, e.g. for error-coloured clouds.
* ``evaluate_ply(path, gt, ...)`` reads a PLY (a mesh if it has faces) and names it in errors.

The algorithm, with MATLAB's names:

1. ``Qdata = reducePts_haa(Qdata, 0.2)``: random-order greedy 0.2 mm thinning
   (:mod:`mocha_mvs.evaluation.reduce`).
2. ``Ddata = MaxDistCP(Qstl, Qdata, BB, 60)``, ``Dstl = MaxDistCP(Qdata, Qstl, BB, 60)``: exact
   Euclidean 1-NN distances, except that points outside the 60 mm cube grid
   ``[BB1, BB1 + (floor((BB2 - BB1)/60) + 1) * 60)`` keep 60 (:func:`in_cube_grid`). The STL-to-data
   search targets all reduced points, masked or not.
3. ``DataInMask``: ``round((q - BB1)/Res + 1)`` with MATLAB's round (half away from zero), 1-based,
   inside ``size(ObsMask)`` and true in ObsMask; BB in float64 (:func:`points_in_mask`).
4. ``StlAbovePlane = P' * [q; 1] > 0``, strict (:func:`above_plane`).
5. Statistics: acc = mean of Ddata over DataInMask with Ddata < 20 (strict; larger distances are
   dropped, not clamped), comp = mean of Dstl over StlAbovePlane with Dstl < 20, overall = their
   mean; medians, variances (N - 1) and counts as ComputeStat_web.m.

Only distances below 20 mm reach the statistics, so the searches stop at 20 mm (60 mm with
``return_distances``, where distances that MATLAB leaves at or above 60 read 60).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from mocha_mvs.errors import MochaInputError
from mocha_mvs.evaluation.dtu_gt import DTUGroundTruth, check_points, load_dtu_ground_truth
from mocha_mvs.evaluation.mesh_sampling import mesh_sup_samp
from mocha_mvs.evaluation.reduce import (
    REDUCE_RADIUS,
    cpu_workers,
    load_permutation,
    permutation_to_order,
    reduce_points,
    visiting_order,
)

__all__ = [
    "CUBE",
    "MAX_DIST",
    "DTUGroundTruth",
    "ScanResult",
    "above_plane",
    "evaluate_ply",
    "evaluate_scan",
    "in_cube_grid",
    "load_dtu_ground_truth",
    "nn_distance",
    "points_in_mask",
    "round_half_away",
]

CUBE = 60.0  # MaxDistCP's MaxDist: cube size, search reach and the distance points outside keep
MAX_DIST = 20.0  # ComputeStat_web.m's outlier cut (strict <)


def round_half_away(x: np.ndarray) -> np.ndarray:
    """MATLAB's ``round``: to the nearest integer, ties away from zero (numpy rounds ties to even)."""
    f = np.floor(x)
    frac = x - f  # exact in float64
    return np.where(x >= 0, f + (frac >= 0.5), f + (frac > 0.5))


def in_cube_grid(q: np.ndarray, bb: np.ndarray, cube: float = CUBE) -> np.ndarray:
    """Whether MaxDistCP gives point q a distance at all: q lies in one of the cubes
    ``Low <= q < Low + cube`` with ``Low = BB(1,:) + [x y z] * cube``, ``x = 0..floor((BB2 - BB1)/cube)``.

    Args:
        q: N x 3 float64.
        bb: 2 x 3 float64 [min; max].

    Returns:
        N bool. The comparisons use MATLAB's own ``Low`` and ``High = Low + cube`` in float64, so a
        point on a cube face falls where MATLAB puts it.
    """
    inside = np.ones(len(q), dtype=bool)
    top = np.floor((bb[1] - bb[0]) / cube)
    for a in range(3):
        x = q[:, a]
        k = np.clip(np.floor((x - bb[0, a]) / cube), 0, top[a])
        low = bb[0, a] + k * cube
        hit = (x >= low) & (x < low + cube)
        # Misses are points outside the grid, or on a face where the computed floor is one off.
        miss = np.flatnonzero(~hit)
        for dk in (-1.0, 1.0):
            kk = np.clip(k[miss] + dk, 0, top[a])
            low = bb[0, a] + kk * cube
            hit[miss] |= (x[miss] >= low) & (x[miss] < low + cube)
        inside &= hit
    return inside


def points_in_mask(q: np.ndarray, obs_mask: np.ndarray, bb: np.ndarray, res: float) -> np.ndarray:
    """``DataInMask``: the voxel ``round((q - BB(1,:))/Res + 1)`` (1-based, MATLAB round) is inside
    the mask array and true.

    Args:
        q: N x 3 float64.
        obs_mask: X x Y x Z bool, indexed [x, y, z].
        bb: 2 x 3 float64; only row 0 is used.
        res: voxel size.

    Returns:
        N bool.
    """
    ok = np.ones(len(q), dtype=bool)
    vox = np.empty((len(q), 3), dtype=np.int64)
    for a in range(3):
        v = round_half_away((q[:, a] - bb[0, a]) / res + 1.0)
        ok &= (v > 0) & (v <= obs_mask.shape[a])
        vox[:, a] = np.where(ok, v, 1)
    inside = np.zeros(len(q), dtype=bool)
    idx = np.flatnonzero(ok)
    inside[idx] = obs_mask[vox[idx, 0] - 1, vox[idx, 1] - 1, vox[idx, 2] - 1]
    return inside


def above_plane(q: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """``StlAbovePlane``: ``P' * [q; 1] > 0`` (strict). q: N x 3, plane: (4,)."""
    return q[:, 0] * plane[0] + q[:, 1] * plane[1] + q[:, 2] * plane[2] + plane[3] > 0


def nn_distance(query: np.ndarray, target: np.ndarray, upper: float, workers: int | None = None,
                tree: cKDTree | None = None) -> np.ndarray:
    """Exact Euclidean distance from each query point to its nearest target, ``inf`` beyond ``upper``.

    The distance is recomputed from the found neighbour as ``sqrt(dx*dx + dy*dy + dz*dz)``, as the
    kd-tree search behind MATLAB's ``knnsearch`` reports it.

    Args:
        query: N x 3 float64.
        target: M x 3 float64.
        upper: search reach (mm); farther neighbours give ``inf``.
        workers: threads for the query (default: all CPUs).
        tree: a ready ``cKDTree(target)``.

    Returns:
        N float64.
    """
    out = np.full(len(query), np.inf)
    if len(query) == 0 or len(target) == 0:
        return out
    tree = cKDTree(target) if tree is None else tree
    _, nn = tree.query(query, k=1, distance_upper_bound=upper * (1.0 + 1e-9), workers=cpu_workers(workers))
    hit = np.flatnonzero(nn < len(target))
    diff = query[hit] - target[nn[hit]]
    d = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
    d = np.sqrt(d)
    out[hit] = np.where(d <= upper, d, np.inf)
    return out


def _stats(d: np.ndarray) -> tuple[float, float, float]:
    """mean, median and variance (N - 1, as MATLAB's var; 0 for one value), NaN when empty."""
    if len(d) == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(np.mean(d))
    return mean, float(np.median(d)), float(np.var(d, ddof=1)) if len(d) > 1 else 0.0


@dataclass
class ScanResult:
    """The statistics of one scan (ComputeStat_web.m; MATLAB names in brackets).

    Attributes:
        scan: the scan number.
        acc: mean distance of the counted reconstruction points to the STL [MeanData], mm.
        comp: mean distance of the counted STL points to the reconstruction [MeanStl], mm.
        overall: (acc + comp) / 2, mm.
        n_data: reconstruction points counted: in the mask, distance < 20 [nData].
        n_stl: STL points counted: above the plane, distance < 20 [nStl].
        median_acc, var_acc: [MedData], [VarData] (variance with N - 1).
        median_comp, var_comp: [MedStl], [VarStl].
        n_in: input points (after MeshSupSamp for a mesh).
        n_reduced: points after the 0.2 mm reduction.
        n_data_in_mask: reduced points in the ObsMask [sum(DataInMask)].
        n_stl_above_plane: STL points above the plane [sum(StlAbovePlane)].
        seconds: wall time per stage.
        reduced_xyz, d_data, data_in_mask, d_stl, stl_above_plane: with ``return_distances`` only:
            [Qdata] R x 3, [Ddata] R (capped at 60), [DataInMask] R, [Dstl] M (capped at 60),
            [StlAbovePlane] M.
    """

    scan: int
    acc: float
    comp: float
    overall: float
    n_data: int
    n_stl: int
    median_acc: float
    var_acc: float
    median_comp: float
    var_comp: float
    n_in: int
    n_reduced: int
    n_data_in_mask: int
    n_stl_above_plane: int
    seconds: dict[str, float] = field(default_factory=dict)
    reduced_xyz: np.ndarray | None = field(default=None, repr=False)
    d_data: np.ndarray | None = field(default=None, repr=False)
    data_in_mask: np.ndarray | None = field(default=None, repr=False)
    d_stl: np.ndarray | None = field(default=None, repr=False)
    stl_above_plane: np.ndarray | None = field(default=None, repr=False)

    STAT_KEYS = ("acc", "comp", "overall", "n_data", "n_stl", "median_acc", "var_acc", "median_comp", "var_comp",
                 "n_in", "n_reduced", "n_data_in_mask", "n_stl_above_plane")

    def without_arrays(self) -> ScanResult:
        """A copy without the per-point arrays (small enough to send between processes)."""
        return ScanResult(**{k: getattr(self, k) for k in ("scan", *self.STAT_KEYS, "seconds")})


def _visiting_order(n: int, seed: int, perm, label: str) -> np.ndarray:
    if perm is None:
        return visiting_order(n, seed)
    if isinstance(perm, (str, os.PathLike)):
        return load_permutation(perm, n)
    return permutation_to_order(perm, n, source=f"{label}: permutation")


def evaluate_scan(pred_xyz: np.ndarray, gt: DTUGroundTruth, seed: int = 0, perm=None, *,
                  faces: np.ndarray | None = None, workers: int | None = None, return_distances: bool = False,
                  label: str = "prediction") -> ScanResult:
    """Evaluate one reconstruction against its scan's ground truth, as the official code does.

    Args:
        pred_xyz: N x 3 points (mm), any float dtype (widened to float64).
        gt: from :func:`load_dtu_ground_truth`.
        seed: seeds the visiting order ``default_rng(seed).permutation(N)`` when ``perm`` is None.
        perm: a visiting permutation to replay: a .mat (variable ``p``) or .npy path, or an array;
            1-based (MATLAB) or 0-based. Its length must be N (after mesh upsampling).
        faces: F x 3 vertex indices: ``pred_xyz`` are mesh vertices, upsampled by MeshSupSamp.
        workers: threads (default: all CPUs).
        return_distances: keep the per-point arrays (see :class:`ScanResult`).
        label: names the input in error messages.

    Returns:
        the :class:`ScanResult`.

    Raises:
        MochaInputError: empty or non-finite points, bad faces, or a permutation that does not fit.
    """
    w = cpu_workers(workers)
    t0 = time.perf_counter()
    q = check_points(pred_xyz, label)
    if faces is not None:
        faces = np.asarray(faces)
        if (faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu"
                or (faces.size and (faces.min() < 0 or faces.max() >= len(q)))):
            raise MochaInputError(f"{label}: faces must be F x 3 vertex indices in 0..{len(q) - 1}")
        q = mesh_sup_samp(q, faces, REDUCE_RADIUS)
    order = _visiting_order(len(q), seed, perm, label)
    t1 = time.perf_counter()
    keep = reduce_points(q, order, REDUCE_RADIUS, workers=w)
    n_in = len(q)
    q = q[keep].astype(np.float64)  # MATLAB's plyread widens to double
    del keep, order
    t2 = time.perf_counter()

    with ThreadPoolExecutor(max_workers=1) as ex:  # the tree build releases the GIL: overlap it with the masks
        qtree_future = ex.submit(cKDTree, q, balanced_tree=False, compact_nodes=False)
        in_mask = points_in_mask(q, gt.obs_mask, gt.bb, gt.res)
        data_grid = in_cube_grid(q, gt.bb)
        stl_above = above_plane(gt.stl, gt.plane)
        stl_grid = in_cube_grid(gt.stl, gt.bb)
        stl_tree = gt.stl_tree
        qtree = qtree_future.result()
    t3 = time.perf_counter()

    # Queries go in the kd-trees' leaf order: spatially coherent queries run about twice as fast.
    reach = CUBE if return_distances else MAX_DIST

    # data -> stl: only points in the mask are counted, so only they are searched (unless asked).
    want = data_grid if return_distances else data_grid & in_mask
    sel = qtree.indices[want[qtree.indices]]
    d_data = np.full(len(q), CUBE)
    d_data[sel] = np.minimum(nn_distance(q[sel], gt.stl, reach, w, tree=stl_tree), CUBE)
    t4 = time.perf_counter()

    # stl -> data: the targets are all reduced points, masked or not.
    want = stl_grid if return_distances else stl_grid & stl_above
    sel = stl_tree.indices[want[stl_tree.indices]]
    d_stl = np.full(len(gt.stl), CUBE)
    d_stl[sel] = np.minimum(nn_distance(gt.stl[sel], q, reach, w, tree=qtree), CUBE)
    del qtree
    t5 = time.perf_counter()

    acc_d = d_data[in_mask]
    acc_d = acc_d[acc_d < MAX_DIST]
    comp_d = d_stl[stl_above]
    comp_d = comp_d[comp_d < MAX_DIST]
    acc, med_acc, var_acc = _stats(acc_d)
    comp, med_comp, var_comp = _stats(comp_d)
    result = ScanResult(
        scan=gt.scan, acc=acc, comp=comp, overall=(acc + comp) / 2, n_data=len(acc_d), n_stl=len(comp_d),
        median_acc=med_acc, var_acc=var_acc, median_comp=med_comp, var_comp=var_comp,
        n_in=n_in, n_reduced=len(q), n_data_in_mask=int(in_mask.sum()), n_stl_above_plane=int(stl_above.sum()),
        seconds={"prepare": t1 - t0, "reduce": t2 - t1, "masks_and_tree": t3 - t2, "acc": t4 - t3, "comp": t5 - t4,
                 "total": time.perf_counter() - t0})
    if return_distances:
        result.reduced_xyz, result.d_data, result.data_in_mask = q, d_data, in_mask
        result.d_stl, result.stl_above_plane = d_stl, stl_above
    return result


def evaluate_ply(path: str | os.PathLike, gt: DTUGroundTruth, seed: int = 0, perm=None, *,
                 workers: int | None = None, return_distances: bool = False) -> ScanResult:
    """:func:`evaluate_scan` on a PLY file: a point cloud, or a mesh (faces) upsampled by MeshSupSamp.

    Raises:
        MochaInputError: the file is missing, empty or has NaN points.
        MochaFormatError: not a readable PLY.
    """
    from mocha_mvs.io.ply import read_ply

    t0 = time.perf_counter()
    cloud = read_ply(path)
    xyz, faces = cloud.xyz, cloud.faces
    del cloud  # colours and normals are not needed: free them before the evaluation
    t_read = time.perf_counter() - t0
    result = evaluate_scan(xyz, gt, seed, perm, faces=faces, workers=workers, return_distances=return_distances,
                           label=os.fspath(path))
    result.seconds = {"read": t_read, **result.seconds, "total": result.seconds["total"] + t_read}
    return result
