"""A quality measure of a fused cloud on real photos with object masks (issue 27), pure numpy.

Real scans have no dense ground truth, but DTU-layout scans ship an object mask per view. A point on
the object projects inside the mask of every view that sees it; a stray depth estimate ("speckle":
background, sky, floating blobs) projects outside the masks of many views. :func:`mask_quality`
counts both, and :func:`mocha_mvs.demo.mask_share` reports the same counts (:func:`view_counts`) its own way.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SPECKLE_OUTSIDE_FRACTION", "view_counts", "mask_quality"]

# Issue 27's speckle definition: a point outside the masks of more than 10 % of the views that see
# it. A small tolerance, not zero, because DTU's hand-drawn masks are a few pixels loose or tight at
# the silhouette, so a true surface point near the outline can miss one mask of many.
SPECKLE_OUTSIDE_FRACTION = 0.10
# The same visibility depth as mocha_core.geometry.MIN_VISIBLE_DEPTH (checked by the unit test), kept
# here as a literal so that this module needs numpy only.
MIN_VISIBLE_DEPTH = 1e-3


def view_counts(xyz: np.ndarray, cameras: list, masks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per point, how many views see it and how many of those have it inside their mask.

    A view *sees* a point when the point is in front of it (camera depth > ``MIN_VISIBLE_DEPTH``) and
    its projection, rounded to the nearest pixel centre, lies inside the view's image (the mask's
    ``H x W``).

    Args:
        xyz: ``N x 3`` points (world, the cameras' unit).
        cameras: one :class:`~mocha_mvs.io.cams.CamFile` (``K`` at the mask's size) per view.
        masks: one ``H x W`` bool object mask per camera.

    Returns:
        ``(seen, inside)``, two ``N`` int64 arrays, ``inside <= seen``.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    n = len(pts)
    seen = np.zeros(n, np.int64)
    inside = np.zeros(n, np.int64)
    for cam, mask in zip(cameras, masks, strict=True):
        mask = np.asarray(mask, dtype=bool)
        h, w = mask.shape
        T = np.asarray(cam.cam_T_world, dtype=np.float64)
        p_cam = pts @ T[:3, :3].T + T[:3, 3]
        p = p_cam @ np.asarray(cam.K, dtype=np.float64).T
        z = p_cam[:, 2]
        # As in mocha_core.geometry.project: clamp the divisor so points behind stay finite; they are
        # dropped by the depth test below.
        uv = p[:, :2] / np.maximum(p[:, 2:3], MIN_VISIBLE_DEPTH)
        # Pixel centres are integers, so a pixel covers [x - 0.5, x + 0.5): round to the nearest
        # (half to even).
        u = np.rint(uv[:, 0])
        v = np.rint(uv[:, 1])
        vis = (z > MIN_VISIBLE_DEPTH) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        hit = np.zeros(n, bool)
        hit[vis] = mask[v[vis].astype(np.int64), u[vis].astype(np.int64)]
        seen += vis
        inside += hit
    return seen, inside


def mask_quality(xyz: np.ndarray, cameras: list, masks: list[np.ndarray],
                 speckle_fraction: float = SPECKLE_OUTSIDE_FRACTION) -> dict[str, float]:
    """How well a fused cloud agrees with the object masks of a set of views.

    A view *sees* a point as :func:`view_counts` says (the counts :func:`mocha_mvs.demo.mask_share`
    reports too).

    Args:
        xyz: ``N x 3`` points (world, the cameras' unit).
        cameras: one :class:`~mocha_mvs.io.cams.CamFile` (``K`` 3 x 3 at the mask's size,
            ``cam_T_world`` 4 x 4) per view.
        masks: one ``H x W`` bool object mask per camera (sizes may differ between views).
        speckle_fraction: the share of seeing views a point may fall outside of before it counts as
            speckle (issue 27: 0.10).

    Returns:
        ``inside_all``: % of the seen points that fall inside the mask of every view that sees them;
        ``speckle``: % of the seen points that fall outside the masks of more than
        ``speckle_fraction`` of the views that see them; ``n_points``: N; ``n_unseen``: points no
        view sees (excluded from both shares, which are 0.0 when no point is seen).
    """
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz: expected N x 3 points, got shape {pts.shape}")
    if len(cameras) != len(masks):
        raise ValueError(f"{len(cameras)} cameras but {len(masks)} masks")
    n = len(pts)
    seen, inside = view_counts(pts, cameras, masks)
    any_seen = seen > 0
    n_seen = int(any_seen.sum())
    outside = seen - inside
    speckle = outside > speckle_fraction * seen
    return {"inside_all": float(100 * np.mean(inside[any_seen] == seen[any_seen])) if n_seen else 0.0,
            "speckle": float(100 * np.mean(speckle[any_seen])) if n_seen else 0.0,
            "n_points": int(n),
            "n_unseen": int(n - n_seen)}
