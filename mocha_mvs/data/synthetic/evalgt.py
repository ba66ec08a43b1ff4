"""Ground truth of the DTU evaluation layout: STL points, ObsMask and Plane, as the official code reads them.

* STL (``Points/stl/stl{scan:03d}_total.ply``): area-uniform samples of the scene meshes (the ground
  only within the scanned square), kept where at least one camera sees them (depth test against
  the GT depth maps), then greedily thinned at 0.2 mm in a seeded random order: the rule of the
  official ``reducePts_haa`` (no two kept points within 0.2 mm, every dropped point within 0.2 mm of a
  kept one), so the evaluator does not need to reduce it again. float32 xyz, world frame, mm.
* ObsMask (``ObsMask/ObsMask{scan}_10.mat``): voxels within ``MARGIN_MM`` = 10 mm of an STL point,
  on a grid of ``OBS_RES_MM``. ``BB`` (2 x 3, row 1 = min, row 2 = max) bounds the STL with a
  12 mm pad; voxel i (1-based) is centred at ``BB(1,:) + (i-1) * Res``, so the official lookup
  ``round((q - BB(1,:)) / Res + 1)`` finds the voxel of every STL point, and it is True.
* Plane (``ObsMask/Plane{scan}.mat``): ``P`` (4 x 1) = the ground's unit normal (pointing up, to the
  objects) and offset, moved ``PLANE_BELOW_GROUND_MM`` below the ground, so ``P' [q; 1] > 0`` keeps
  the objects and the ground surface itself.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from mocha_mvs.data.synthetic.scene import SCAN_HALF_WIDTH_MM, Scene

__all__ = ["STL_SAMPLE_DENSITY", "STL_MIN_DIST_MM", "MARGIN_MM", "OBS_RES_MM", "BB_PAD_MM",
           "PLANE_BELOW_GROUND_MM", "sample_surface", "greedy_thin", "observation_mask", "ground_plane"]

STL_SAMPLE_DENSITY = 8.0  # raw samples per mm^2 before the 0.2 mm thinning (about 5 per mm^2 after)
STL_MIN_DIST_MM = 0.2
MARGIN_MM = 10.0
OBS_RES_MM = 2.0
BB_PAD_MM = 12.0
PLANE_BELOW_GROUND_MM = 1.0


def _sample_mesh(vertices: np.ndarray, faces: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    tri = vertices[faces]  # F x 3 x 3
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = int(round(area.sum() * density))
    cdf = np.cumsum(area)
    f = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1]), len(faces) - 1)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def sample_surface(scene: Scene, rng: np.random.Generator, density: float = STL_SAMPLE_DENSITY) -> np.ndarray:
    """Area-uniform points on the objects and on the scanned part of the ground.

    Returns:
        N x 3 float64 world-frame points (mm).
    """
    parts = []
    h = SCAN_HALF_WIDTH_MM
    n_ground = int(round((2 * h) ** 2 * density))
    g = np.zeros((n_ground, 3))
    g[:, :2] = rng.uniform(-h, h, size=(n_ground, 2))
    parts.append(g)
    for ob in scene.objects[1:]:
        pts = _sample_mesh(np.asarray(ob.mesh.vertices), np.asarray(ob.mesh.faces), density, rng)
        parts.append(pts[pts[:, 2] > 0.0])  # the sunk base is inside the table
    return scene.to_world(np.concatenate(parts))


def greedy_thin(points: np.ndarray, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Random-order greedy thinning: visit points in a seeded random order, keep a point unless a kept
    point lies within ``radius``.

    The sequential rule is evaluated in parallel rounds (the lexicographically-first maximal
    independent set): a point is decided as soon as all its earlier neighbours are decided, which
    gives exactly the sequential result in a handful of vectorised passes.

    Args:
        points: N x 3.
        radius: minimum distance between kept points (pairs at distance <= radius conflict).

    Returns:
        sorted indices of the kept points.
    """
    n = len(points)
    rank = np.empty(n, dtype=np.int64)
    rank[rng.permutation(n)] = np.arange(n)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    a, b = pairs[:, 0], pairs[:, 1]
    swap = rank[a] > rank[b]
    early = np.where(swap, b, a)  # visited first
    late = np.where(swap, a, b)
    state = np.zeros(n, dtype=np.int8)  # 0 undecided, 1 kept, -1 dropped
    while True:
        live = state[late] == 0
        early, late = early[live], late[live]
        if len(late) == 0:
            break
        blocked = np.zeros(n, dtype=bool)
        blocked[late[state[early] == 0]] = True
        killed = np.zeros(n, dtype=bool)
        killed[late[state[early] == 1]] = True
        undecided = state == 0
        state[undecided & killed] = -1
        state[undecided & ~killed & ~blocked] = 1
    state[state == 0] = 1  # points whose earlier neighbours were all dropped (or that have none)
    return np.flatnonzero(state == 1)


def observation_mask(stl: np.ndarray, res: float = OBS_RES_MM, margin: float = MARGIN_MM,
                     pad: float = BB_PAD_MM) -> tuple[np.ndarray, np.ndarray]:
    """ObsMask and BB for STL points.

    Returns:
        (mask, BB): X x Y x Z bool indexed [x, y, z] (voxel i centred at ``BB[0] + i * res``, 0-based),
        and the 2 x 3 float64 box [min; max] with ``max = min + (shape - 1) * res``.
    """
    lo = np.floor(stl.min(axis=0) - pad)
    shape = np.ceil((stl.max(axis=0) + pad - lo) / res).astype(np.int64) + 1
    bb = np.stack([lo, lo + (shape - 1) * res]).astype(np.float64)
    # MATLAB round() is half away from zero; points are never exactly on a half-voxel in practice,
    # and both roundings land on a voxel within res/2 of the point, which the margin covers.
    vox = np.round((stl.astype(np.float64) - lo) / res).astype(np.int64)
    occ = np.zeros(tuple(shape), dtype=bool)
    occ[vox[:, 0], vox[:, 1], vox[:, 2]] = True
    dist = ndimage.distance_transform_edt(~occ, sampling=res)
    return dist <= margin, bb


def ground_plane(scene: Scene, below: float = PLANE_BELOW_GROUND_MM) -> np.ndarray:
    """P (4 x 1): ``P' [q; 1] > 0`` for world points q above ``z_scene = -below``."""
    n = scene.world_T_scene[:3, :3] @ np.array([0.0, 0.0, 1.0])
    origin = scene.to_world(np.array([[0.0, 0.0, -below]]))[0]
    return np.concatenate([n, [-(n @ origin)]]).reshape(4, 1)
