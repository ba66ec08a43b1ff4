"""An analytic scene (a sphere in front of a plane) rendered exactly for given cameras.

Used by the fusion tests and ``bench/fusion_speed.py``: exact ray intersection gives ground-truth
depth maps (camera z) and the true surface, so fused points can be checked against it. The scene is
placed from the cameras alone: centred where their optical axes come closest, sized by the mean
camera distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AnalyticScene", "scene_for_cameras", "render_depth"]


@dataclass(frozen=True)
class AnalyticScene:
    """A sphere (centre, radius) in front of a plane (point, unit normal towards the cameras); world units."""

    center: np.ndarray
    radius: float
    plane_point: np.ndarray
    plane_normal: np.ndarray

    def distance(self, points: np.ndarray) -> np.ndarray:
        """N distances of N x 3 world points to the scene surface (sphere or plane, whichever is nearer)."""
        d_sphere = np.abs(np.linalg.norm(points - self.center, axis=1) - self.radius)
        d_plane = np.abs((points - self.plane_point) @ self.plane_normal)
        return np.minimum(d_sphere, d_plane)


def scene_for_cameras(cam_T_worlds: list[np.ndarray]) -> AnalyticScene:
    """Place the scene where the optical axes of the 4 x 4 world-to-camera matrices converge."""
    centres, axes = [], []
    for T in cam_T_worlds:
        R, t = T[:3, :3], T[:3, 3]
        centres.append(-R.T @ t)
        axes.append(R[2])  # the optical axis in world coordinates is the third row of R
    centres, axes = np.array(centres), np.array(axes)
    # Least-squares point nearest to all axes: sum (I - a a^T) (x - c) = 0.
    A = sum(np.eye(3) - np.outer(a, a) for a in axes)
    b = sum((np.eye(3) - np.outer(a, a)) @ c for a, c in zip(axes, centres))
    focus = np.linalg.solve(A, b)
    dist = float(np.mean(np.linalg.norm(centres - focus, axis=1)))
    mean_axis = axes.mean(0) / np.linalg.norm(axes.mean(0))
    return AnalyticScene(center=focus, radius=0.12 * dist, plane_point=focus + 0.2 * dist * mean_axis,
                         plane_normal=-mean_axis)


def render_depth(scene: AnalyticScene, K: np.ndarray, cam_T_world: np.ndarray, height: int, width: int) -> np.ndarray:
    """H x W float64 depth (camera z) of the nearest hit, 0 where the ray misses (pixel centres at integers)."""
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    centre = -R.T @ t
    ys, xs = np.mgrid[0:height, 0:width]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]).astype(np.float64)  # 3 x HW
    # Camera-frame rays with z = 1, so the ray parameter of a hit is its depth.
    dirs = R.T @ np.linalg.solve(K, pix)  # 3 x HW, world
    depth = np.full(xs.size, np.inf)
    denom = scene.plane_normal @ dirs
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = ((scene.plane_point - centre) @ scene.plane_normal) / denom
    depth = np.where(t_plane > 0, t_plane, depth)
    oc = centre - scene.center
    a = np.sum(dirs * dirs, axis=0)
    b = dirs.T @ oc
    c = oc @ oc - scene.radius**2
    disc = b * b - a * c
    hit = disc >= 0
    t_sphere = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / a, np.inf)
    depth = np.where((t_sphere > 0) & (t_sphere < depth), t_sphere, depth)
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(height, width)
