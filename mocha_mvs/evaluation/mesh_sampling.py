"""MeshSupSamp: the official DTU code's triangle upsampling of a mesh into points, vectorised.

The mex source (``MeshSupSamp_web/MeshSupSamp.cpp``) returns all vertices, then for each triangle
(Q0, Q1, Q2) in order, with ``v1 = Q1 - Q0``, ``v2 = Q2 - Q0``, ``l_i = |v_i|``::

    Thr = Thresh * sqrt(l1 * l2 / |v1 x v2|);  n_i = floor(l_i / Thr)
    for c1 = 0..n1, for c2 = 0..n2:  k_i = (c_i + 0.5) / n_i;  if k1 + k2 < 1: emit k1*v1 + k2*v2 + Q0

all in double. ``c_i = n_i`` gives ``k_i > 1`` and ``n_i = 0`` gives ``k_i = inf``, so only
``c_i < n_i`` can emit; degenerate triangles (NaN or zero area) emit nothing. The output order is
the mex's (vertices, then triangles, c1-major), which matters when a visiting permutation is
replayed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mesh_sup_samp"]


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])


def mesh_sup_samp(vertices: np.ndarray, faces: np.ndarray, thresh: float = 0.2,
                  max_candidates: int = 1 << 23) -> np.ndarray:
    """Upsample a triangle mesh exactly as the official ``MeshSupSamp(Qdata, Tri, 0.2)``.

    Args:
        vertices: V x 3 positions (widened to float64).
        faces: F x 3 0-based vertex indices.
        thresh: the sampling distance (mm).
        max_candidates: grid points tested at a time (bounds memory; same result).

    Returns:
        (V + S) x 3 float64: the vertices, then the S triangle samples.
    """
    q = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    q0 = q[f[:, 0]]
    v1 = q[f[:, 1]] - q0
    v2 = q[f[:, 2]] - q0
    l1, l2 = _norm(v1), _norm(v2)
    cross = np.stack([v1[:, 1] * v2[:, 2] - v1[:, 2] * v2[:, 1],
                      v1[:, 2] * v2[:, 0] - v1[:, 0] * v2[:, 2],
                      v1[:, 0] * v2[:, 1] - v1[:, 1] * v2[:, 0]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        thr = thresh * np.sqrt(l1 * l2 / _norm(cross))
        n1 = np.floor(l1 / thr)
        n2 = np.floor(l2 / thr)
    tri = np.flatnonzero((n1 >= 1) & (n2 >= 1) & np.isfinite(n1) & np.isfinite(n2))
    # One "row" per (triangle, c1) with n2 grid points each, in the mex's order.
    rows_per_tri = n1[tri].astype(np.int64)
    row_tri = np.repeat(tri, rows_per_tri)
    row_c1 = np.arange(len(row_tri)) - np.repeat(np.cumsum(rows_per_tri) - rows_per_tri, rows_per_tri)
    row_len = n2[row_tri].astype(np.int64)
    ends = np.cumsum(row_len)
    out = [q]
    start = 0
    while start < len(row_tri):
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + max_candidates, side="right")))
        t = np.repeat(row_tri[start:stop], row_len[start:stop])
        c1 = np.repeat(row_c1[start:stop], row_len[start:stop]).astype(np.float64)
        c2 = (np.arange(len(t)) - np.repeat(ends[start:stop] - row_len[start:stop] - base,
                                            row_len[start:stop])).astype(np.float64)
        k1 = (c1 + 0.5) / n1[t]
        k2 = (c2 + 0.5) / n2[t]
        ok = k1 + k2 < 1
        t, k1, k2 = t[ok], k1[ok, None], k2[ok, None]
        out.append(k1 * v1[t] + k2 * v2[t] + q0[t])
        start = stop
    return np.concatenate(out) if len(out) > 1 else q.copy()
