"""reducePts_haa, exactly: the random-order greedy 0.2 mm thinning of the official DTU evaluation.

MATLAB (``reducePts_haa.m``) visits the points in the order ``RandOrd = randperm(N)`` and, if the
visited point is still set, clears every point within ``radius`` of it (``rangesearch``, distance
``<= radius``, the point itself included) and sets it again. The kept set depends only on the
visiting order: it is the lexicographically first maximal independent set of the ``<= radius``
neighbour graph in that order,

    point p is kept  <=>  no neighbour of p visited before p is kept.

Here that set is computed without a Python loop over the points:

1. Neighbour pairs (:func:`neighbour_pairs`): scipy ``cKDTree.query_pairs`` per spatial slab, the
   slabs in threads (the tree code releases the GIL). Candidates are searched a hair wider than
   ``radius`` and each is re-checked with the distance MATLAB's search gives,
   ``sqrt(dx*dx + dy*dy + dz*dz) <= radius`` in float64.
2. The greedy in parallel rounds (:func:`greedy_in_order`, Blelloch, Fineman and Shun, SPAA 2012):
   each round keeps every undecided point that has no undecided earlier neighbour and removes its
   later neighbours. A round is a few numpy passes over the pairs still undecided; a random order
   needs O(log N) rounds (4 on the 2 M-point synthetic case). The result is the sequential one,
   point for point. An adversarial order (e.g. the identity on a spatially sorted cloud) makes the
   rounds a long chain; after ``_MAX_ROUNDS`` the rest is finished by the sequential loop.

Large clouds are processed in blocks of consecutive visiting ranks (``block_points``): a block's
points are first tested against the points kept by the earlier blocks (a 1-NN query, the
nearest kept point re-checked with the exact distance), then the greedy runs on the block's
survivors alone. The set is the same; pairs only form inside a block, so
memory stays bounded (a block is a random subsample, so it has few pairs).

:func:`reduce_points_reference` is MATLAB's loop written out (O(N^2)), for the tests.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from mocha_mvs.errors import MochaFormatError, MochaInputError

__all__ = [
    "REDUCE_RADIUS",
    "cpu_workers",
    "greedy_in_order",
    "load_permutation",
    "neighbour_pairs",
    "permutation_to_order",
    "reduce_points",
    "reduce_points_reference",
    "visiting_order",
]

REDUCE_RADIUS = 0.2  # mm, ``dst`` in BaseEvalMain_web.m
# Candidates are searched at radius * (1 + _SLACK) and then filtered with the exact distance, so
# that the tree's own rounding can never drop a pair MATLAB would find.
_SLACK = 1e-6
_MIN_SLAB_POINTS = 200_000  # below this, one slab: threads would cost more than they save
_SLAB_POINTS = 2_000_000  # at most this many points per slab, so that a slab's pairs stay small
_MAX_ROUNDS = 64
# Blocks of visiting ranks; 10 M keeps the 8.3 M-point benchmark case in one block. At 30 M points
# (3 blocks) the pairs of one block take a few hundred MB.
DEFAULT_BLOCK_POINTS = 10_000_000


def cpu_workers(workers: int | None = None) -> int:
    """The number of threads to use: ``workers`` if positive, else the CPUs this process may use."""
    if workers is not None and workers > 0:
        return int(workers)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _index_dtype(n: int) -> type:
    return np.int32 if n < 2**31 - 1 else np.int64


def visiting_order(n: int, seed: int = 0) -> np.ndarray:
    """The seeded visiting order: ``numpy.random.default_rng(seed).permutation(n)`` (0-based).

    MATLAB's ``randperm`` stream cannot be reproduced from numpy; pass a dumped permutation
    (:func:`load_permutation`) to replay one exactly.
    """
    return np.random.default_rng(seed).permutation(n)


def permutation_to_order(p: np.ndarray, n: int, source: str = "permutation") -> np.ndarray:
    """Validate a permutation of N points and return it as a 0-based visiting order (int64, N).

    ``p`` may be 1-based (MATLAB's ``randperm``: it contains N and not 0) or 0-based (contains 0).

    Raises:
        MochaInputError: ``p`` is not a permutation of 1..N or 0..N-1; the message starts with
            ``source`` (the file it came from).
    """
    p = np.asarray(p)
    if p.dtype.kind not in "iuf" or p.size == 0:
        raise MochaInputError(f"{source}: expected a numeric permutation vector, got dtype {p.dtype} "
                              f"and shape {p.shape}")
    p = p.reshape(-1)
    if p.size != n:
        raise MochaInputError(f"{source}: the permutation has {p.size} entries but the point cloud has {n} points")
    if p.dtype.kind == "f":
        if not np.all(np.isfinite(p)) or not np.all(p == np.round(p)):
            raise MochaInputError(f"{source}: the permutation holds non-integer values")
    order = p.astype(np.int64)
    lo = int(order.min())
    if lo == 1:
        order -= 1
    elif lo != 0:
        raise MochaInputError(f"{source}: a permutation must hold 1..N (or 0..N-1), its smallest value is {lo}")
    if int(order.max()) != n - 1 or np.any(np.bincount(order, minlength=n) != 1):
        raise MochaInputError(f"{source}: not a permutation: some indices repeat or are missing")
    return order


def load_permutation(path: str | os.PathLike, n: int) -> np.ndarray:
    """Read a visiting permutation of ``n`` points: a .mat with variable ``p`` (as MATLAB's
    ``p = randperm(N)`` saves it, 1-based) or a .npy vector (1-based, or 0-based if it holds 0).

    Returns:
        the 0-based visiting order, int64 (N,).

    Raises:
        MochaInputError: the file is missing or is not a permutation of ``n`` points.
        MochaFormatError: unreadable, or a .mat file without ``p``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MochaInputError(f"{path}: permutation file not found")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".mat":
        from mocha_mvs.evaluation.dtu_gt import read_mat

        p = read_mat(path, ("p",))["p"]
    elif ext == ".npy":
        try:
            p = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise MochaFormatError(path, f"not a readable .npy file ({e})") from None
    else:
        raise MochaFormatError(path, "expected a .mat (variable p) or .npy permutation file")
    return permutation_to_order(p, n, source=path)


def _close(x: np.ndarray, ix, y: np.ndarray, iy, radius: float) -> np.ndarray:
    """``sqrt(dx*dx + dy*dy + dz*dz) <= radius`` between the rows ``x[ix]`` and ``y[iy]``.

    Summed in x, y, z order, as MATLAB's range search (nanoflann) computes it; float32 values are
    widened exactly; one coordinate at a time, so that no P x 3 copy is made.
    """
    s = np.asarray(x[ix, 0], dtype=np.float64) - y[iy, 0]
    s *= s
    for k in (1, 2):
        t = np.asarray(x[ix, k], dtype=np.float64) - y[iy, k]
        t *= t
        s += t
    np.sqrt(s, out=s)
    return s <= radius


def _pairs_in(pts: np.ndarray, radius: float, core: tuple[int, float] | None) -> tuple[np.ndarray, np.ndarray]:
    """All pairs of ``pts`` (float64) within ``radius``; with ``core = (axis, lo)`` only those with
    an end at ``pts[:, axis] >= lo``."""
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    pairs = tree.query_pairs(radius * (1.0 + _SLACK), output_type="ndarray")
    del tree
    a, b = pairs[:, 0], pairs[:, 1]
    if core is not None:
        axis, lo = core
        keep = pts[a, axis] >= lo
        keep |= pts[b, axis] >= lo
        a, b = a[keep], b[keep]
    ok = _close(pts, a, pts, b, radius)
    return a[ok], b[ok]


def neighbour_pairs(xyz: np.ndarray, radius: float = REDUCE_RADIUS,
                    workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every unordered pair of points at distance ``<= radius``, each pair once.

    The cloud is cut into slabs of equal count along its longest axis (one per thread, more for a
    big cloud so that the pairs in flight stay small). Slab k holds its
    core ``[b_k, b_k+1)`` plus a margin of one radius below; a pair is taken from the slab that
    holds the pair's upper end in its core, so every pair is found exactly once.

    Args:
        xyz: N x 3 float32 or float64 (float32 values are widened exactly, as MATLAB's plyread does).
        radius: the distance (inclusive).
        workers: threads (default: all CPUs).

    Returns:
        (i, j): P int32 point indices (int64 beyond 2**31 points), unordered within a pair.
    """
    n = len(xyz)
    itype = _index_dtype(n)
    w = cpu_workers(workers)
    if n < 2:
        return np.zeros(0, itype), np.zeros(0, itype)
    n_slabs = 1 if n < 2 * _MIN_SLAB_POINTS else max(min(w, n // _MIN_SLAB_POINTS), -(-n // _SLAB_POINTS))
    if n_slabs == 1:
        a, b = _pairs_in(np.asarray(xyz, dtype=np.float64), radius, None)
        return a.astype(itype), b.astype(itype)
    axis = int(np.argmax(np.ptp(xyz, axis=0)))
    # float64, like the core test in _pairs_in: numpy would compare float32 data with a float32-rounded
    # bound, and a point between the two roundings would belong to no slab's core.
    c = xyz[:, axis].astype(np.float64)
    cuts = np.quantile(c, np.linspace(0.0, 1.0, n_slabs + 1)[1:-1])
    margin = radius * (1.0 + _SLACK)
    bounds = [-np.inf, *cuts.tolist(), np.inf]

    def slab(k: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = bounds[k], bounds[k + 1]
        sel = c < hi
        if k > 0:
            sel &= c >= lo - margin
        idx = np.flatnonzero(sel).astype(itype)
        del sel
        a, b = _pairs_in(xyz[idx].astype(np.float64), radius, None if k == 0 else (axis, lo))
        return idx[a], idx[b]

    with ThreadPoolExecutor(max_workers=w) as ex:
        parts = list(ex.map(slab, range(n_slabs)))
    i = np.concatenate([p[0] for p in parts])
    parts = [p[1] for p in parts]
    return i, np.concatenate(parts)


def _greedy_sequential(n: int, lo: np.ndarray, hi: np.ndarray, removed: np.ndarray) -> None:
    """MATLAB's loop on what is left: visit the ranks in order over a CSR of the pairs (lo < hi)."""
    srt = np.argsort(lo, kind="stable")
    nbr = hi[srt]
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(lo, minlength=n), out=ptr[1:])
    for r in np.unique(lo):
        if not removed[r]:
            removed[nbr[ptr[r]:ptr[r + 1]]] = True


def greedy_in_order(i: np.ndarray, j: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """The random-order greedy independent set of a neighbour graph (see the module docstring).

    Args:
        i, j: P point indices, the neighbour pairs (any orientation; no self-pairs). Both are
            overwritten.
        rank: N, the visiting position of each point (a permutation of 0..N-1).

    Returns:
        keep: N bool, in point order.
    """
    n = len(rank)
    removed = np.zeros(n, dtype=bool)  # indexed by rank
    if len(i):
        np.take(rank, i, out=i, mode="clip")  # in place; the indices are valid, "clip" only skips a copy
        np.take(rank, j, out=j, mode="clip")
        lo = np.minimum(i, j)  # orient each pair: lo is visited first
        hi = np.maximum(i, j, out=j)
        has_earlier = np.zeros(n, dtype=bool)
        rounds = 0
        while lo.size:
            if rounds == _MAX_ROUNDS:
                _greedy_sequential(n, lo, hi, removed)
                break
            rounds += 1
            has_earlier[hi] = True
            root = ~has_earlier[lo]  # pairs whose first end has no undecided earlier neighbour: it is kept
            has_earlier[hi] = False
            removed[hi[root]] = True
            alive = ~root
            del root
            alive &= ~removed[lo]
            alive &= ~removed[hi]
            lo, hi = lo[alive], hi[alive]
            del alive
    return ~removed[rank]


def _ranks(order: np.ndarray) -> np.ndarray:
    n = len(order)
    rank = np.empty(n, dtype=_index_dtype(n))
    rank[order] = np.arange(n, dtype=rank.dtype)
    return rank


def reduce_points(xyz: np.ndarray, order: np.ndarray, radius: float = REDUCE_RADIUS, workers: int | None = None,
                  block_points: int = DEFAULT_BLOCK_POINTS) -> np.ndarray:
    """reducePts_haa: which points the greedy ``radius`` thinning keeps when visiting in ``order``.

    Args:
        xyz: N x 3 float32 or float64 points (mm).
        order: N, the 0-based visiting order (``RandOrd - 1``), e.g. :func:`visiting_order`.
        radius: mm, inclusive.
        workers: threads (default: all CPUs).
        block_points: visiting ranks per block (memory bound for huge clouds; same result).

    Returns:
        keep: N bool; ``xyz[keep]`` is MATLAB's ``ptsOut`` (in the input order).
    """
    n = len(xyz)
    if n <= block_points:
        i, j = neighbour_pairs(xyz, radius, workers)
        return greedy_in_order(i, j, _ranks(order))
    w = cpu_workers(workers)
    keep = np.zeros(n, dtype=bool)
    kept_xyz = kept_tree = None
    for start in range(0, n, block_points):
        ids = order[start:start + block_points]  # this block, in visiting order
        pts = xyz[ids].astype(np.float64)
        if kept_tree is not None:
            _, nn = kept_tree.query(pts, k=1, distance_upper_bound=radius * (1.0 + _SLACK), workers=w)
            near = np.flatnonzero(nn < len(kept_xyz))
            near = near[_close(pts, near, kept_xyz, nn[near], radius)]
            free = np.ones(len(ids), dtype=bool)
            free[near] = False
            ids, pts = ids[free], pts[free]
            del nn, near, free
        i, j = neighbour_pairs(pts, radius, w)
        keep[ids[greedy_in_order(i, j, np.arange(len(ids)))]] = True
        del i, j, pts
        if start + block_points < n:
            kept_xyz = xyz[keep].astype(np.float64)
            kept_tree = cKDTree(kept_xyz, balanced_tree=False, compact_nodes=False)
    return keep


def reduce_points_reference(xyz: np.ndarray, order: np.ndarray, radius: float = REDUCE_RADIUS) -> np.ndarray:
    """MATLAB's reducePts_haa loop written out with brute-force range searches: O(N^2), tests only."""
    keep = np.ones(len(xyz), dtype=bool)
    for p in order:
        if keep[p]:
            keep[_close(xyz, slice(None), xyz, p, radius)] = False
            keep[p] = True
    return keep
