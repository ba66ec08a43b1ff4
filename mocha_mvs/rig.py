"""Sanity checks of a camera rig (numpy, float64): do the cameras look at a common scene?

A camera file holding camera-to-world instead of world-to-camera, or a pose in another unit, still
parses; it is caught here because the principal rays of neighbouring views stop converging in
front of both cameras within the depth range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RayCheck", "principal_ray_check"]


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
