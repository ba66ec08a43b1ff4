"""Sanity checks of a camera rig (numpy, float64): do the cameras look at a common scene?

A camera file holding camera-to-world instead of world-to-camera, or a pose in another unit, still
parses; it is caught here because the principal rays of neighbouring views stop converging in
front of both cameras within the depth range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RayCheck", "principal_ray_check", "unconverging_views"]


@dataclass(frozen=True)
class RayCheck:
    """Where the principal rays of a reference and a source camera come closest.

    Attributes:
        depth_ref, depth_src: depth of the closest-approach midpoint in each camera.
        gap: distance between the two rays there (world units).
        angle_deg: angle between the two optical axes.
    """

    depth_ref: float
    depth_src: float
    gap: float
    angle_deg: float


def principal_ray_check(ref_T_world: np.ndarray, src_T_world: np.ndarray) -> RayCheck:
    """Closest approach of the optical axes of two cameras given as 4 x 4 world-to-camera matrices."""
    def centre_axis(T):
        R, t = T[:3, :3], T[:3, 3]
        return -R.T @ t, R.T @ np.array([0.0, 0.0, 1.0])

    c1, a1 = centre_axis(ref_T_world)
    c2, a2 = centre_axis(src_T_world)
    # Minimise |c1 + s a1 - (c2 + u a2)| over (s, u): a 2x2 linear system (unit axes).
    b = a1 @ a2
    w = c1 - c2
    denom = 1.0 - b * b
    if denom < 1e-12:  # parallel axes: no convergence point
        return RayCheck(np.inf, np.inf, float(np.linalg.norm(np.cross(w, a1))), 0.0)
    s = (b * (a2 @ w) - (a1 @ w)) / denom
    u = ((a2 @ w) - b * (a1 @ w)) / denom
    p1, p2 = c1 + s * a1, c2 + u * a2
    mid = 0.5 * (p1 + p2)
    depth_ref = float((ref_T_world[:3, :3] @ mid + ref_T_world[:3, 3])[2])
    depth_src = float((src_T_world[:3, :3] @ mid + src_T_world[:3, 3])[2])
    angle = float(np.degrees(np.arccos(np.clip(b, -1.0, 1.0))))
    return RayCheck(depth_ref, depth_src, float(np.linalg.norm(p1 - p2)), angle)


def unconverging_views(scan) -> list[int]:
    """Reference views of a scan (:class:`~mocha_mvs.io.scan.ScanLayout`) whose optical axis and its best
    source's do not meet in front of both cameras within the depth range (``mocha check``'s rig test).

    A view without sources passes; the depth range is tested only where the cam file has one and the
    axes are more than 2 degrees apart (nearly parallel axes meet anywhere).
    """
    # A pose in the wrong unit or convention usually makes neighbouring optical axes meet behind a camera
    # or far outside the depth range. (Not every mix-up: DTU's rig is nearly symmetric under a
    # camera-to-world swap; only image evidence such as masks exposes that one, see tests/test_real_dtu.py.)
    bad = []
    for ref, srcs in zip(scan.pairs.refs, scan.pairs.sources, strict=True):
        if not srcs:
            continue
        cam = scan.camera(ref)
        rc = principal_ray_check(cam.cam_T_world, scan.camera(srcs[0]).cam_T_world)
        ok = rc.depth_ref > 0 and rc.depth_src > 0
        if ok and cam.depth_line.value != "none" and rc.angle_deg > 2.0:
            lo, hi = cam.depth_range()
            ok = 0.5 * lo <= rc.depth_ref <= 2.0 * hi
        if not ok:
            bad.append(ref)
    return bad
