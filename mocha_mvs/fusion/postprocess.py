"""Optional clean-up of a fused cloud through Open3D: voxel downsampling, statistical outlier
removal, normals. Open3D is imported here only, when one of them is asked for."""

from __future__ import annotations

import numpy as np

__all__ = ["postprocess"]


def postprocess(xyz: np.ndarray, rgb: np.ndarray, *, voxel: float | None = None,
                outlier_neighbors: int | None = None, outlier_std: float = 2.0, normals: bool = False,
                normal_radius: float | None = None, camera_centres: np.ndarray | None = None):
    """Downsample, remove outliers and estimate normals.

    Args:
        xyz: N x 3 float32 points; rgb: N x 3 uint8.
        voxel: voxel edge (world units) for ``voxel_down_sample`` (points and colours averaged per voxel).
        outlier_neighbors: if given, ``remove_statistical_outlier(outlier_neighbors, outlier_std)``.
        normals: estimate normals (hybrid KNN search: 30 neighbours within ``normal_radius``, by
            default 5 voxels or 1 % of the cloud's bounding-box diagonal).
        camera_centres: V x 3; normals are flipped to face the mean camera centre (DTU cameras all sit
            on one side of the object).

    Returns:
        (xyz, rgb, normals or None) as numpy arrays (float32, uint8, float32).
    """
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    if voxel:
        cloud = cloud.voxel_down_sample(voxel)
    if outlier_neighbors:
        cloud, _ = cloud.remove_statistical_outlier(nb_neighbors=int(outlier_neighbors), std_ratio=float(outlier_std))
    out_normals = None
    if normals and len(cloud.points):
        if normal_radius is None:
            extent = np.asarray(cloud.get_max_bound()) - np.asarray(cloud.get_min_bound())
            normal_radius = 5 * voxel if voxel else 0.01 * float(np.linalg.norm(extent))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
        out_normals = np.asarray(cloud.normals).astype(np.float32)
        if camera_centres is not None:
            towards = np.asarray(camera_centres).mean(0)[None] - np.asarray(cloud.points)
            flip = np.sum(out_normals * towards, axis=1) < 0
            out_normals[flip] *= -1
    out_xyz = np.asarray(cloud.points).astype(np.float32)
    out_rgb = np.clip(np.round(np.asarray(cloud.colors) * 255.0), 0, 255).astype(np.uint8)
    return out_xyz, out_rgb, out_normals
