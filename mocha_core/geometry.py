"""Camera geometry as pure, differentiable torch functions.

Conventions (``docs/CONVENTIONS.md``): pixel (x, y) = (column, row) with integer coordinates at pixel
centres, so an image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]; ``cam_T_world`` maps world to camera
coordinates (X_cam = R X_world + t); ``src_T_ref`` maps reference-camera to source-camera
coordinates; depth is the camera z coordinate (0 = invalid); disparity is left-referenced and
positive, x_right = x_left - d. Depth hypotheses are ordered far to near (index 0 = depth_max),
uniform in inverse depth.

Every function accepts any floating dtype and device; shapes are in the docstrings and checked.
They run in float32 whatever autocast asks for (autocast off, float16/bfloat16 inputs promoted, float64
kept: :func:`mocha_core.precision.float32_math`), so half inputs give float32 results: the DTU rig's
``K @ t`` is ~1e5 even at 1/4 of 640x512, past float16's 65504, and a bfloat16 pixel coordinate near
1600 is only known to 8 px.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mocha_core.checks import check_shape
from mocha_core.precision import float32_math

__all__ = [
    "scale_intrinsics",
    "crop_intrinsics",
    "pixel_grid",
    "invert_pose",
    "relative_pose",
    "transform_points",
    "backproject",
    "project",
    "reproject_depth",
    "inverse_depth_hypotheses",
    "plane_sweep_warp",
    "projection_matrix",
    "relative_projection",
    "warp_by_depth",
    "disparity_to_depth",
    "depth_to_disparity",
    "stereo_warp",
    "skew",
    "fundamental_matrix",
]

# Points at or behind this camera depth are treated as not visible (same threshold as the
# upstream MVS warps, so the invalid set matches theirs).
MIN_VISIBLE_DEPTH = 1e-3


@float32_math
def scale_intrinsics(K, sx: float, sy: float, pixel_center: bool = True):
    """Intrinsics after resizing the image by (sx, sy) = (W'/W, H'/H).

    With pixel centres at integer coordinates, the continuous coordinate x maps to
    ``sx * (x + 0.5) - 0.5``, so ``cx' = sx * cx + 0.5 * (sx - 1)``; focal lengths scale by sx, sy.
    ``pixel_center=False`` gives the plain ``K[:2] *= s`` that MVSNet-family codes use (exact only
    for pixel-corner coordinates); keep it to reproduce them, never mix the two.

    Args:
        K: ... x 3 x 3 tensor or numpy array (not modified).
        sx, sy: width and height ratios, new / old.

    Returns:
        ... x 3 x 3, same type as ``K`` (float32 for a float16/bfloat16 tensor).
    """
    K2 = K * 1.0
    K2[..., 0, :] = K[..., 0, :] * sx
    K2[..., 1, :] = K[..., 1, :] * sy
    if pixel_center:
        K2[..., 0, 2] = K2[..., 0, 2] + 0.5 * (sx - 1.0)
        K2[..., 1, 2] = K2[..., 1, 2] + 0.5 * (sy - 1.0)
    return K2


@float32_math
def crop_intrinsics(K, x0: float, y0: float):
    """Intrinsics after cropping the image to start at column ``x0``, row ``y0`` (any convention).

    Args:
        K: ... x 3 x 3 tensor or numpy array (not modified).

    Returns:
        ... x 3 x 3 with ``cx - x0``, ``cy - y0``.
    """
    K2 = K * 1.0
    K2[..., 0, 2] = K[..., 0, 2] - x0
    K2[..., 1, 2] = K[..., 1, 2] - y0
    return K2


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel-centre coordinates.

    Returns:
        3 x (H*W): rows (x, y, 1), x = column, row-major order (index = y * W + x).
    """
    y, x = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)])


@float32_math
def invert_pose(a_T_b: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid transform, using R^T (exact for rotations, unlike a general inverse).

    Args:
        a_T_b: B x 4 x 4.

    Returns:
        b_T_a: B x 4 x 4.
    """
    check_shape(a_T_b, ("B", 4, 4), "a_T_b")
    R = a_T_b[:, :3, :3]
    t = a_T_b[:, :3, 3:]
    Rt = R.transpose(1, 2)
    out = torch.zeros_like(a_T_b)
    out[:, :3, :3] = Rt
    out[:, :3, 3:] = -Rt @ t
    out[:, 3, 3] = 1.0
    return out


@float32_math
def relative_pose(src_T_world: torch.Tensor, ref_T_world: torch.Tensor) -> torch.Tensor:
    """Transform from reference-camera to source-camera coordinates.

    Args:
        src_T_world: B x 4 x 4 world-to-source.
        ref_T_world: B x 4 x 4 world-to-reference.

    Returns:
        src_T_ref: B x 4 x 4, ``src_T_world @ inverse(ref_T_world)``.
    """
    dims: dict[str, int] = {}
    check_shape(src_T_world, ("B", 4, 4), "src_T_world", dims)
    check_shape(ref_T_world, ("B", 4, 4), "ref_T_world", dims)
    return src_T_world @ invert_pose(ref_T_world)


@float32_math
def transform_points(b_T_a: torch.Tensor, points_a: torch.Tensor) -> torch.Tensor:
    """Apply a rigid transform to points.

    Args:
        b_T_a: B x 4 x 4.
        points_a: B x 3 x N.

    Returns:
        points_b: B x 3 x N.
    """
    dims: dict[str, int] = {}
    check_shape(b_T_a, ("B", 4, 4), "b_T_a", dims)
    check_shape(points_a, ("B", 3, "N"), "points_a", dims)
    return b_T_a[:, :3, :3] @ points_a + b_T_a[:, :3, 3:]


@float32_math
def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to camera coordinates, ``X = depth * K^-1 (x, y, 1)``.

    Args:
        depth: B x 1 x H x W camera z (0 gives the camera centre).
        K: B x 3 x 3.

    Returns:
        points_cam: B x 3 x H x W.
    """
    dims: dict[str, int] = {}
    check_shape(depth, ("B", 1, "H", "W"), "depth", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    b, _, h, w = depth.shape
    rays = torch.linalg.solve(K, pixel_grid(h, w, depth.device, depth.dtype).expand(b, 3, h * w))  # B x 3 x HW
    return (rays * depth.reshape(b, 1, h * w)).reshape(b, 3, h, w)


@float32_math
def project(points_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection.

    Args:
        points_cam: B x 3 x N camera coordinates.
        K: B x 3 x 3.

    Returns:
        (uv, z): B x 2 x N pixel coordinates (x, y) and B x 1 x N camera depth. The divisor is
        clamped at MIN_VISIBLE_DEPTH so uv stays finite; points behind the camera are not masked
        here: test ``z > MIN_VISIBLE_DEPTH`` for visibility.
    """
    dims: dict[str, int] = {}
    check_shape(points_cam, ("B", 3, "N"), "points_cam", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    p = K @ points_cam
    z = p[:, 2:3]
    uv = p[:, :2] / z.clamp(min=MIN_VISIBLE_DEPTH)
    return uv, points_cam[:, 2:3]


@float32_math
def reproject_depth(depth_ref: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor,
                    src_T_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each reference pixel lands in the source view, and at which source depth.

    Args:
        depth_ref: B x 1 x H x W.
        K_ref, K_src: B x 3 x 3.
        src_T_ref: B x 4 x 4.

    Returns:
        (uv_src, z_src): B x 2 x H x W source pixel coordinates (x, y) and B x 1 x H x W depth in
        the source camera.
    """
    b, _, h, w = depth_ref.shape
    pts = backproject(depth_ref, K_ref).reshape(b, 3, h * w)
    uv, z = project(transform_points(src_T_ref, pts), K_src)
    return uv.reshape(b, 2, h, w), z.reshape(b, 1, h, w)


@float32_math
def inverse_depth_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num: int) -> torch.Tensor:
    """Depth planes uniform in inverse depth, ordered far to near.

    Args:
        depth_min, depth_max: B (positive, depth_max > depth_min).
        num: number of planes D >= 2.

    Returns:
        B x D depths; index 0 = depth_max, index D-1 = depth_min.
    """
    check_shape(depth_min, ("B",), "depth_min")
    check_shape(depth_max, ("B",), "depth_max")
    steps = torch.linspace(0.0, 1.0, num, device=depth_min.device, dtype=depth_min.dtype)  # D
    inv_far, inv_near = 1.0 / depth_max, 1.0 / depth_min
    inv = inv_far[:, None] + steps[None, :] * (inv_near - inv_far)[:, None]  # B x D
    return 1.0 / inv


def _normalised_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """B x 2 x ... pixel coordinates -> B x ... x 2 grid for ``grid_sample(align_corners=True)``."""
    x = uv[:, 0] / ((width - 1) / 2.0) - 1.0
    y = uv[:, 1] / ((height - 1) / 2.0) - 1.0
    return torch.stack([x, y], dim=-1)


@float32_math
def projection_matrix(K: torch.Tensor, cam_T_world: torch.Tensor) -> torch.Tensor:
    """MVSNet-style 4 x 4 projection ``[[K @ cam_T_world[:3, :4]], [0, 0, 0, 1]]``.

    Args:
        K: B x 3 x 3; cam_T_world: B x 4 x 4.

    Returns:
        B x 4 x 4.
    """
    dims: dict[str, int] = {}
    check_shape(K, ("B", 3, 3), "K", dims)
    check_shape(cam_T_world, ("B", 4, 4), "cam_T_world", dims)
    P = torch.zeros_like(cam_T_world)
    P[:, :3, :4] = K @ cam_T_world[:, :3, :4]
    P[:, 3, 3] = 1.0
    return P


@float32_math
def relative_projection(src_P_world: torch.Tensor, ref_P_world: torch.Tensor) -> torch.Tensor:
    """``P_src @ inv(P_ref)`` of two :func:`projection_matrix` results: reference pixels scaled by depth
    (``(d x, d y, d, 1)``) to source pixels scaled by source depth; the ``src_P_ref`` of
    :func:`plane_sweep_warp`.

    Args:
        src_P_world, ref_P_world: B x 4 x 4.

    Returns:
        src_P_ref: B x 4 x 4.
    """
    dims: dict[str, int] = {}
    check_shape(src_P_world, ("B", 4, 4), "src_P_world", dims)
    check_shape(ref_P_world, ("B", 4, 4), "ref_P_world", dims)
    return src_P_world @ torch.linalg.inv(ref_P_world)


@float32_math
def plane_sweep_warp(src: torch.Tensor, K_src: torch.Tensor, K_ref: torch.Tensor, src_T_ref: torch.Tensor,
                     depths: torch.Tensor, return_mask: bool = False, src_P_ref: torch.Tensor | None = None):
    """Warp source features onto the reference view for D depth hypotheses per pixel.

    For each reference pixel p and hypothesis d: X = d K_ref^-1 p, q = K_src (R X + t), sampled
    bilinearly with zero padding (``grid_sample(align_corners=True)`` is the integer-pixel-centre
    convention). Points at or behind the source camera sample zero.

    Args:
        src: B x C x Hs x Ws source features (any resolution; K_src must match it).
        K_src: B x 3 x 3.
        K_ref: B x 3 x 3 (matching the output resolution H x W).
        src_T_ref: B x 4 x 4.
        depths: B x D x H x W per-pixel hypotheses, or B x D fronto-parallel planes (then H, W are
            taken from ``src``).
        return_mask: also return the validity mask.
        src_P_ref: optional B x 4 x 4 ``P_src @ inv(P_ref)`` of :func:`projection_matrix`; when given,
            the pixel-to-ray rotation and the translation are read from it instead of being composed
            as ``K_src R K_ref^-1`` and ``K_src t`` (K and src_T_ref are then only checked). Same maths;
            it reproduces the float32 rounding of IGEV-MVS/MVSNet-family warps, whose released weights
            and reference fixtures were made with it (the composed form differs by ~1e-6 relative).

    Returns:
        warped: B x C x D x H x W; with ``return_mask`` also B x D x H x W bool (in front of the
        source camera and inside its image).
    """
    dims: dict[str, int] = {}
    check_shape(src, ("B", "C", "Hs", "Ws"), "src", dims)
    check_shape(K_src, ("B", 3, 3), "K_src", dims)
    check_shape(K_ref, ("B", 3, 3), "K_ref", dims)
    check_shape(src_T_ref, ("B", 4, 4), "src_T_ref", dims)
    b, c, hs, ws = src.shape
    if depths.dim() == 2:
        check_shape(depths, ("B", "D"), "depths", dims)
        depths = depths[:, :, None, None].expand(-1, -1, hs, ws)
    check_shape(depths, ("B", "D", "H", "W"), "depths", dims)
    _, d, h, w = depths.shape
    # rot maps reference pixels to source rays: K_src R K_ref^-1, so each hypothesis costs one scale.
    if src_P_ref is not None:
        check_shape(src_P_ref, ("B", 4, 4), "src_P_ref", dims)
        rot = src_P_ref[:, :3, :3]
        trans = src_P_ref[:, :3, 3:]
    else:
        rot = K_src @ src_T_ref[:, :3, :3] @ torch.linalg.inv(K_ref)  # B x 3 x 3
        trans = K_src @ src_T_ref[:, :3, 3:]  # B x 3 x 1
    rays = rot @ pixel_grid(h, w, src.device, src.dtype).expand(b, 3, h * w)  # B x 3 x HW
    pts = rays[:, :, None, :] * depths.reshape(b, 1, d, h * w) + trans[:, :, None, :]  # B x 3 x D x HW
    z = pts[:, 2]  # B x D x HW
    visible = z > MIN_VISIBLE_DEPTH
    # Send invisible points far outside the image instead of dividing by ~0 (no inf/NaN in the grid).
    uv = torch.where(visible[:, None], pts[:, :2] / torch.where(visible, z, torch.ones_like(z))[:, None],
                     torch.full_like(pts[:, :2], -1e4))  # B x 2 x D x HW
    grid = _normalised_grid(uv, hs, ws).reshape(b, d * h, w, 2)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    warped = warped.reshape(b, c, d, h, w)
    if not return_mask:
        return warped
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= ws - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= hs - 1)
    return warped, (visible & inside).reshape(b, d, h, w)


@float32_math
def warp_by_depth(src: torch.Tensor, K_src: torch.Tensor, K_ref: torch.Tensor, src_T_ref: torch.Tensor,
                  depth_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source image into the reference view with a per-pixel reference depth.

    This is the reconstruction the MVS REMP needs (the paper's E with each source camera's K, R, T).

    Args:
        src: B x C x Hs x Ws.
        K_src, K_ref: B x 3 x 3.
        src_T_ref: B x 4 x 4.
        depth_ref: B x 1 x H x W.

    Returns:
        (warped, valid): B x C x H x W and B x 1 x H x W bool.
    """
    check_shape(depth_ref, ("B", 1, "H", "W"), "depth_ref")
    warped, valid = plane_sweep_warp(src, K_src, K_ref, src_T_ref, depth_ref, return_mask=True)
    return warped[:, :, 0], valid


@float32_math
def disparity_to_depth(disparity: torch.Tensor, focal: torch.Tensor | float, baseline: torch.Tensor | float):
    """``depth = focal * baseline / disparity``; non-positive disparity gives depth 0 (invalid).

    Args:
        disparity: B x 1 x H x W (pixels).
        focal: fx in pixels at the disparity's resolution (float or B tensor).
        baseline: in the depth unit (float or B tensor).

    Returns:
        depth: B x 1 x H x W.
    """
    fb = _per_batch(focal, disparity) * _per_batch(baseline, disparity)
    valid = disparity > 0
    return torch.where(valid, fb / torch.where(valid, disparity, torch.ones_like(disparity)),
                       torch.zeros_like(disparity))


@float32_math
def depth_to_disparity(depth: torch.Tensor, focal: torch.Tensor | float, baseline: torch.Tensor | float):
    """Inverse of :func:`disparity_to_depth`; non-positive depth gives disparity 0.

    Args:
        depth: B x 1 x H x W.

    Returns:
        disparity: B x 1 x H x W.
    """
    return disparity_to_depth(depth, focal, baseline)


def _per_batch(value, like: torch.Tensor) -> torch.Tensor:
    v = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    return v.reshape(-1, *([1] * (like.dim() - 1))) if v.dim() == 1 else v


@float32_math
def stereo_warp(right: torch.Tensor, disparity_left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp the right image onto the left view: ``out(x, y) = right(x - d(x, y), y)``.

    Args:
        right: B x C x H x W.
        disparity_left: B x 1 x H x W, left-referenced, positive.

    Returns:
        (warped, valid): B x C x H x W and B x 1 x H x W bool (sample inside the right image).
    """
    dims: dict[str, int] = {}
    check_shape(right, ("B", "C", "H", "W"), "right", dims)
    check_shape(disparity_left, ("B", 1, "H", "W"), "disparity_left", dims)
    b, _, h, w = right.shape
    grid = pixel_grid(h, w, right.device, right.dtype)[:2].reshape(1, 2, h, w)
    uv = torch.cat([grid[:, :1] - disparity_left, grid[:, 1:].expand(b, 1, h, w)], dim=1)  # B x 2 x H x W
    warped = F.grid_sample(right, _normalised_grid(uv, h, w), mode="bilinear", padding_mode="zeros",
                           align_corners=True)
    valid = (uv[:, :1] >= 0) & (uv[:, :1] <= w - 1)
    return warped, valid


@float32_math
def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix [v]_x with [v]_x u = v x u.

    Args:
        v: B x 3.

    Returns:
        B x 3 x 3.
    """
    check_shape(v, ("B", 3), "v")
    z = torch.zeros_like(v[:, 0])
    return torch.stack([torch.stack([z, -v[:, 2], v[:, 1]], -1),
                        torch.stack([v[:, 2], z, -v[:, 0]], -1),
                        torch.stack([-v[:, 1], v[:, 0], z], -1)], dim=1)


@float32_math
def fundamental_matrix(K_ref: torch.Tensor, K_src: torch.Tensor, src_T_ref: torch.Tensor) -> torch.Tensor:
    """Fundamental matrix with ``x_src^T F x_ref = 0`` for homogeneous pixel coordinates.

    Args:
        K_ref, K_src: B x 3 x 3.
        src_T_ref: B x 4 x 4.

    Returns:
        F: B x 3 x 3, ``K_src^-T [t]_x R K_ref^-1``.
    """
    R = src_T_ref[:, :3, :3]
    t = src_T_ref[:, :3, 3]
    E = skew(t) @ R
    return torch.linalg.inv(K_src).transpose(1, 2) @ E @ torch.linalg.inv(K_ref)
