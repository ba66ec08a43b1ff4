"""A DTU-like camera rig: 49 cameras in six serpentine rows on a spherical cap around the object.

Learned from the real DTU cameras (``../shared/data/dtu_scan24``): seen from the object, the 49
centres lie 640-686 mm away, in rows of 5, 6, 8, 9, 10 and 11 cameras (the robot path runs along a
row and back along the next: views 0-4, 5-10, 11-18, 19-27, 28-37, 38-48), neighbours about
10.5 degrees apart along a row and about 10 degrees apart between rows; every optical axis passes
1-6 degrees from the object centre; all views share one K (1600x1200: fx 2892.33, fy 2883.18,
cx 823.21, cy 619.07). Here the rows are rings around the vertical through the object centre at
polar angles 20..67.5 degrees, so the top row looks down steeply and the bottom row grazes the table.

Coordinates: the rig is built in the *scene* frame (z up, ground plane z = 0, object centre above
the origin) and returned as world-to-camera matrices of the *world* frame given by
``world_T_scene`` (see ``scene.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocha_core.geometry import scale_intrinsics
from mocha_mvs.errors import MochaInputError

__all__ = ["DTU_K_1600x1200", "DTU_SIZE", "DTU_ROWS", "Rig", "make_rig", "look_at"]

DTU_SIZE = (1600, 1200)
DTU_K_1600x1200 = np.array([[2892.330458, 0.0, 823.205295],
                            [0.0, 2883.175240, 619.070897],
                            [0.0, 0.0, 1.0]])
DTU_ROWS = (5, 6, 8, 9, 10, 11)
ROW_POLAR_DEG = tuple(20.0 + 9.5 * k for k in range(len(DTU_ROWS)))
ALONG_ROW_STEP_DEG = 10.5
RADIUS_MM = 665.0
RADIUS_JITTER_MM = 20.0  # DTU centres lie 640-686 mm from the object
AIM_JITTER_MM = 25.0  # optical axes miss the object centre by 1-6 degrees at ~665 mm


@dataclass(frozen=True)
class Rig:
    """Cameras sharing one K.

    Attributes:
        K: 3 x 3 intrinsics for ``size``.
        cam_T_world: V x 4 x 4 world-to-camera.
        size: (width, height) of the images ``K`` belongs to.
    """

    K: np.ndarray
    cam_T_world: np.ndarray
    size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.cam_T_world.shape[0])

    @property
    def centers(self) -> np.ndarray:
        """V x 3 camera centres in world coordinates."""
        R = self.cam_T_world[:, :3, :3]
        t = self.cam_T_world[:, :3, 3]
        return -np.einsum("vji,vj->vi", R, t)

    def resized(self, size: tuple[int, int]) -> Rig:
        """The same cameras with K scaled (pixel-centre convention) to another image size."""
        sx, sy = size[0] / self.size[0], size[1] / self.size[1]
        return Rig(K=scale_intrinsics(self.K, sx, sy), cam_T_world=self.cam_T_world.copy(), size=tuple(size))


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """4 x 4 world-to-camera of a camera at ``center`` looking at ``target``, image y pointing along -up."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def _dtu_positions() -> list[tuple[float, float]]:
    """(polar, azimuth) in degrees of the 49 views, in the DTU serpentine order."""
    out = []
    for row, (n, polar) in enumerate(zip(DTU_ROWS, ROW_POLAR_DEG, strict=True)):
        step = ALONG_ROW_STEP_DEG / np.sin(np.radians(polar))
        az = (np.arange(n) - (n - 1) / 2.0) * step
        if row % 2 == 1:
            az = az[::-1]
        out += [(polar, float(a)) for a in az]
    return out


def make_rig(size: tuple[int, int], world_T_scene: np.ndarray, target_scene: np.ndarray, num_views: int = 49,
             seed: int = 0) -> Rig:
    """The DTU-like rig for an image ``size``.

    Args:
        size: (width, height); K is the DTU 1600x1200 K scaled with ``scale_intrinsics``.
        world_T_scene: 4 x 4 scene-to-world transform.
        target_scene: 3, the point the cameras aim at (object centre, scene frame, mm).
        num_views: 49 gives the full rig in DTU order; fewer keeps the ``num_views`` views nearest
            to the middle of the cap (renumbered 0..num_views-1 in DTU order), so small test
            scans still have close neighbours.
        seed: jitter of the distances and aim points (deterministic).

    Returns:
        :class:`Rig` in world coordinates.
    """
    if not 2 <= num_views <= 49:
        raise MochaInputError(f"--views must be between 2 and 49, got {num_views}")
    rng = np.random.default_rng([seed, 0x516])
    positions = _dtu_positions()
    up = np.array([0.0, 0.0, 1.0])
    poses = []
    dirs = []
    for polar, az in positions:
        p, a = np.radians(polar), np.radians(az)
        # Azimuth 0 faces the scene's -y side (the "front" of the table).
        d = np.array([np.sin(p) * np.sin(a), -np.sin(p) * np.cos(a), np.cos(p)])
        center = target_scene + d * (RADIUS_MM + rng.uniform(-RADIUS_JITTER_MM, RADIUS_JITTER_MM))
        aim = target_scene + rng.uniform(-AIM_JITTER_MM, AIM_JITTER_MM, size=3) * np.array([1.0, 1.0, 0.5])
        poses.append(look_at(center, aim, up))
        dirs.append(d)
    dirs = np.array(dirs)
    keep = np.arange(49)
    if num_views < 49:
        mid = dirs.mean(axis=0)
        mid /= np.linalg.norm(mid)
        keep = np.sort(np.argsort(-(dirs @ mid), kind="stable")[:num_views])
    scene_T_world = np.linalg.inv(world_T_scene)
    cam_T_world = np.stack([poses[i] @ scene_T_world for i in keep])
    sx, sy = size[0] / DTU_SIZE[0], size[1] / DTU_SIZE[1]
    return Rig(K=scale_intrinsics(DTU_K_1600x1200.copy(), sx, sy), cam_T_world=cam_T_world, size=tuple(size))
