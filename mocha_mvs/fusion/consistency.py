"""Vectorised geometric consistency of reference pixels against a batch of source depth maps.

Semantics (``docs/CONVENTIONS.md``: integer pixel centres, depth = camera z). For a reference pixel
p = (x, y) with depth d: X = d K_ref^-1 p, q = proj(K_src, src_T_ref X), d_s = bilinear(depth_src, q)
with zero outside the image (the ``cv2.remap(INTER_LINEAR, BORDER_CONSTANT)`` of the upstream codes,
which ``grid_sample(zeros, align_corners=True)`` reproduces), X' = ref_T_src (d_s K_src^-1 q) and
p' = proj(K_ref, X'). The errors are ``dist = |p' - p|`` (reference pixels) and
``rel = |z(X') - d| / d``. A check is undefined (errors = inf) where X is at or behind the source
camera, where ``d_s <= 0`` (outside the source image, or an invalid source pixel), or where X' is at or
behind the reference camera: upstream codes leave these cases to the arithmetic (a zero depth
back-projects to the source camera centre), which almost always fails the thresholds anyway; here
they fail by definition. ``mocha_mvs.fusion.reference`` is the same semantics written pixel by
pixel in numpy; the tests hold the two to identical masks.

Speed: the chain of ``transform_points`` / ``project`` calls costs about a dozen passes over
S x N x 3 tensors; at 1600x1152 x 10 sources that is most of the time budget. So the per-source
matrices are composed first (in float64) and each round
trip becomes two 3 x 3 products: ``K_src R K_ref^-1`` applied to ``d (x, y, 1)`` (the plane-sweep
trick of ``mocha_core.geometry.plane_sweep_warp``), with the ``grid_sample`` normalisation folded
into the same matrix, and its inverse path back. Pixels are processed in chunks so the S x N
intermediates stay in cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mocha_core.checks import check_shape
from mocha_core.geometry import MIN_VISIBLE_DEPTH
from mocha_mvs.fusion.config import DYNAMIC_PIXEL_BASE, DYNAMIC_REL_BASE

__all__ = ["RefPixels", "SourceBatch", "ConsistencyErrors", "ref_pixels", "source_batch", "consistency_errors",
           "level_pass", "dynamic_pass", "dynamic_strictness", "sort_sources", "sum_over_sources"]

# Normalised grid coordinate for a point behind the source camera: -4 is 1.5 image widths outside, so
# all four bilinear corners are outside and grid_sample returns 0. Coordinates are clamped to +-8 first
# (still outside) so that grid_sample never converts a huge float to an integer index.
_OUTSIDE = -4.0
_OUTSIDE_LIMIT = 8.0


@dataclass
class RefPixels:
    """The pixels of one reference view that are checked.

    Attributes:
        index: N flat pixel indices (row-major, ``y * W + x``).
        pix: 2 x N pixel coordinates (x, y).
        depth: N reference depths (> 0).
        hom: 3 x N ``d * (x, y, 1)`` = ``K_ref X`` (X in reference-camera coordinates).
    """

    index: torch.Tensor
    pix: torch.Tensor
    depth: torch.Tensor
    hom: torch.Tensor

    def __len__(self) -> int:
        return int(self.index.numel())

    def chunk(self, start: int, stop: int) -> RefPixels:
        """Pixels ``start:stop``."""
        return RefPixels(self.index[start:stop], self.pix[:, start:stop], self.depth[start:stop],
                         self.hom[:, start:stop])


@dataclass
class SourceBatch:
    """S source views prepared for one reference view.

    Attributes:
        depth: S x 1 x Hs x Ws source depth maps.
        fwd: S x 3 x 4, reference ``d (x, y, 1)`` -> ``z (gx, gy, 1)`` with (gx, gy) the
            ``grid_sample`` coordinates in the source and z the source camera depth.
        back: S x 3 x 4, source ``d_s (gx, gy, 1)`` -> ``z' (x', y', 1)`` in the reference.
    """

    depth: torch.Tensor
    fwd: torch.Tensor
    back: torch.Tensor

    def __len__(self) -> int:
        return int(self.depth.shape[0])


@dataclass
class ConsistencyErrors:
    """Round-trip errors of N reference pixels against S sources.

    Attributes:
        dist: S x N reprojection distance in reference pixels (meaningless where not ``valid``).
        rel: S x N relative depth error ``|z' - d| / d`` (meaningless where not ``valid``).
        depth: S x N reprojected depth z' in the reference camera (meaningless where not ``valid``).
        valid: S x N bool, the round trip is defined.
    """

    dist: torch.Tensor
    rel: torch.Tensor
    depth: torch.Tensor
    valid: torch.Tensor


def ref_pixels(depth: torch.Tensor, keep: torch.Tensor | None = None) -> RefPixels:
    """Select the reference pixels to check.

    Args:
        depth: H x W reference depth (0 = invalid).
        keep: optional H x W bool (e.g. the confidence filter); pixels outside it are not checked.

    Returns:
        :class:`RefPixels` of the pixels with ``depth > 0`` (and ``keep``).
    """
    dims: dict[str, int] = {}
    check_shape(depth, ("H", "W"), "depth", dims)
    _, w = depth.shape
    valid = depth > 0
    if keep is not None:
        check_shape(keep, ("H", "W"), "keep", dims)
        valid &= keep
    index = valid.reshape(-1).nonzero().squeeze(1)  # N
    d = depth.reshape(-1)[index]
    pix = torch.stack([(index % w).to(depth.dtype), torch.div(index, w, rounding_mode="floor").to(depth.dtype)])
    hom = torch.cat([pix, torch.ones_like(pix[:1])]) * d  # 3 x N
    return RefPixels(index=index, pix=pix, depth=d, hom=hom)


def _grid_normaliser(height: int, width: int) -> torch.Tensor:
    """3 x 3 map from homogeneous pixel coordinates to ``grid_sample(align_corners=True)`` ones."""
    a, b = 2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)
    return torch.tensor([[a, 0.0, -1.0], [0.0, b, -1.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def source_batch(K_ref: torch.Tensor, ref_T_world: torch.Tensor, depth_src: torch.Tensor, K_src: torch.Tensor,
                 src_T_world: torch.Tensor, dtype: torch.dtype | None = None) -> SourceBatch:
    """Compose the per-source matrices of the round trip (in float64, then cast).

    Args:
        K_ref: 3 x 3; ref_T_world: 4 x 4 world-to-reference.
        depth_src: S x 1 x Hs x Ws source depth maps (0 = invalid).
        K_src: S x 3 x 3; src_T_world: S x 4 x 4.
        dtype: working dtype (default: that of ``depth_src``).

    Returns:
        :class:`SourceBatch`.
    """
    dims: dict[str, int] = {}
    check_shape(K_ref, (3, 3), "K_ref")
    check_shape(ref_T_world, (4, 4), "ref_T_world")
    check_shape(depth_src, ("S", 1, "Hs", "Ws"), "depth_src", dims)
    check_shape(K_src, ("S", 3, 3), "K_src", dims)
    check_shape(src_T_world, ("S", 4, 4), "src_T_world", dims)
    s, _, hs, ws = depth_src.shape
    dtype = depth_src.dtype if dtype is None else dtype
    f64 = dict(dtype=torch.float64, device="cpu")
    K_ref64, K_src64 = K_ref.to(**f64), K_src.to(**f64)
    # A general inverse, not invert_pose's R^T: cam files carry 6 decimals, so R is orthonormal only to
    # ~1e-6 and R^T would shift every round trip by ~1e-3 px against the upstream np.linalg.inv.
    src_T_ref = src_T_world.to(**f64) @ torch.linalg.inv(ref_T_world.to(**f64))  # S x 4 x 4
    ref_T_src = torch.linalg.inv(src_T_ref)
    norm = _grid_normaliser(hs, ws)
    # K's last row is (0, 0, 1), so the third output of each product is the camera depth.
    fwd_M = norm @ K_src64 @ src_T_ref[:, :3, :3] @ torch.linalg.inv(K_ref64)  # S x 3 x 3
    fwd_t = norm @ K_src64 @ src_T_ref[:, :3, 3:]  # S x 3 x 1
    back_M = K_ref64 @ ref_T_src[:, :3, :3] @ torch.linalg.inv(K_src64) @ torch.linalg.inv(norm)
    back_t = K_ref64 @ ref_T_src[:, :3, 3:]
    dev = depth_src.device
    return SourceBatch(depth=depth_src.to(dtype),
                       fwd=torch.cat([fwd_M, fwd_t], 2).to(device=dev, dtype=dtype),
                       back=torch.cat([back_M, back_t], 2).to(device=dev, dtype=dtype))


def consistency_errors(ref: RefPixels, src: SourceBatch) -> ConsistencyErrors:
    """Round-trip errors of the reference pixels against the S sources at once.

    Args:
        ref: N reference pixels (:func:`ref_pixels`).
        src: S sources (:func:`source_batch`), same dtype and device.

    Returns:
        :class:`ConsistencyErrors` with S x N tensors.
    """
    s, n = len(src), len(ref)
    fwd, back = src.fwd, src.back
    # One (3S x 3) @ (3 x N) product: the reference points are shared by all sources (a batched
    # product with an inner size of 3 is ~1.5x slower on CPU).
    hom = torch.addmm(fwd[:, :, 3].reshape(3 * s, 1), fwd[:, :, :3].reshape(3 * s, 3), ref.hom).reshape(s, 3, n)
    z = hom[:, 2:3]  # S x 1 x N source camera depth
    # Points behind the camera can divide onto the image: send them outside (all corners read 0).
    grid = torch.where(z > MIN_VISIBLE_DEPTH, hom[:, :2] / z, _OUTSIDE)  # S x 2 x N, (x, y) normalised
    grid.clamp_(-_OUTSIDE_LIMIT, _OUTSIDE_LIMIT)
    d_src = F.grid_sample(src.depth, grid.transpose(1, 2)[:, None], mode="bilinear", padding_mode="zeros",
                          align_corners=True)[:, 0, 0]  # S x N
    # Back-projection: z' (x', y', 1) = d_s * M (gx, gy, 1) + t.
    ray = torch.baddbmm(back[:, :, 2:3], back[:, :, :2], grid)  # S x 3 x N
    hom2 = torch.addcmul(back[:, :, 3:], ray, d_src[:, None])  # S x 3 x N
    z2 = hom2[:, 2]  # S x N
    valid = (d_src > 0) & (z2 > MIN_VISIBLE_DEPTH)  # d_src > 0 already implies in front of the source
    inv_z2 = z2.clamp(min=MIN_VISIBLE_DEPTH).reciprocal_()
    dx = torch.addcmul(-ref.pix[0], hom2[:, 0], inv_z2)
    dy = torch.addcmul(-ref.pix[1], hom2[:, 1], inv_z2)
    dist = torch.addcmul(dx * dx, dy, dy).sqrt_()
    rel = (z2 - ref.depth).abs_().mul_(ref.depth.reciprocal())
    return ConsistencyErrors(dist=dist, rel=rel, depth=z2, valid=valid)


def level_pass(errors: ConsistencyErrors, levels) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Literal multi-level check: which pixels pass, and the sum and count of the last level.

    Args:
        errors: S x N errors.
        levels: sequence of :class:`mocha_mvs.fusion.config.Level`; the last one's consistent views
            are the ones averaged.

    Returns:
        (passed, depth_sum, count): N bool (some level has >= min_views consistent sources), N sum
        of the reprojected depths consistent at the last level, N number of them.
    """
    passed = torch.zeros(errors.dist.shape[1], dtype=torch.bool, device=errors.dist.device)
    consistent = None
    for level in levels:
        consistent = errors.valid & (errors.dist < level.pixel) & (errors.rel < level.rel)  # S x N
        # uint8 counts (S < 256): summing bools into int64 costs twice as much on CPU.
        passed |= consistent.sum(0, dtype=torch.uint8) >= level.min_views
    if consistent is None:
        raise ValueError("at least one consistency level is needed")
    depth_sum = sum_over_sources(torch.where(consistent, errors.depth, 0.0))
    return passed, depth_sum, consistent.sum(0, dtype=torch.uint8)


def sum_over_sources(values: torch.Tensor) -> torch.Tensor:
    """N column sums of an S x N tensor, added source after source.

    Not ``values.sum(0)``: on the CPU that adds the last ``N mod 32`` columns in another order than the
    others, so a pixel's float32 sum (and its fused point, by an ulp) would depend on where the chunk
    boundaries fall. One fixed order makes the result independent of the chunk size, and so of the
    device's default chunk; it costs S - 1 elementwise additions.

    Example:
        >>> sum_over_sources(torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])).tolist()
        [9.0, 12.0]
    """
    rows = values.unbind(0)
    total = rows[0]
    for row in rows[1:]:
        total = total + row
    return total


def sort_sources(values: torch.Tensor) -> list[torch.Tensor]:
    """Sort along the first axis with an odd-even transposition network.

    ``torch.sort`` over a short axis is 8x slower on CPU than S rounds of elementwise min/max.

    Args:
        values: S x N.

    Returns:
        S tensors of N values, ascending (row k holds the (k+1)-th smallest).
    """
    rows = list(values.unbind(0))
    for r in range(len(rows)):
        for i in range(r % 2, len(rows) - 1, 2):
            rows[i], rows[i + 1] = torch.minimum(rows[i], rows[i + 1]), torch.maximum(rows[i], rows[i + 1])
    return rows


def _scaled_error(errors: ConsistencyErrors, pixel_scale: float, rel_scale: float) -> torch.Tensor:
    """S x N ``max(dist * pixel_scale, rel * rel_scale)`` (inf where undefined).

    A source is consistent at dynamic level i iff this is < i.
    """
    score = torch.maximum(errors.dist * pixel_scale, errors.rel * rel_scale)
    return score.masked_fill_(~errors.valid, float("inf"))


def dynamic_pass(errors: ConsistencyErrors, pixel_scale: float, rel_scale: float,
                 levels=range(2, 11)) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The dynamic check for levels ``i`` with thresholds ``i / pixel_scale`` px, ``i / rel_scale`` relative.

    ``dist < i / a and rel < i / b`` is ``max(a dist, b rel) < i``, so one score per source decides
    every level, and "at least i sources consistent at level i" is "the i-th smallest score < i".
    Same result as :func:`level_pass` with the levels of ``config.levels_for`` up to rounding of the
    last bit (the tests compare the two in float64).

    Args:
        errors: S x N errors.
        pixel_scale, rel_scale: ``4 * 10^t`` and ``1300 * 10^t``.
        levels: the levels i (consecutive integers; the last is the averaged one).

    Returns:
        (passed, depth_sum, count) as :func:`level_pass`.
    """
    levels = list(levels)
    score = _scaled_error(errors, pixel_scale, rel_scale)  # S x N
    ranked = sort_sources(score)
    passed = torch.zeros(score.shape[1], dtype=torch.bool, device=score.device)
    for i in levels:
        if i <= len(ranked):
            passed |= ranked[i - 1] < i
    consistent = score < levels[-1]
    return (passed, sum_over_sources(torch.where(consistent, errors.depth, 0.0)),
            consistent.sum(0, dtype=torch.uint8))


def dynamic_strictness(errors: ConsistencyErrors, levels=range(2, 11)) -> torch.Tensor:
    """Per pixel, the largest 10^t at which it still passes the dynamic check, as ``q = 10^-t``.

    A pixel passes at t iff ``min_i e_(i) / i < 10^-t`` with ``e = max(4 dist, 1300 rel)`` (t = 0
    scores, ascending). IGEV-MVS's bisection re-runs the whole fusion for every trial t; with q
    stored per pixel a trial is a comparison.

    Args:
        errors: S x N errors.

    Returns:
        N float q (inf where no level can pass).
    """
    ranked = sort_sources(_scaled_error(errors, DYNAMIC_PIXEL_BASE, DYNAMIC_REL_BASE))
    q = torch.full_like(ranked[0], float("inf"))
    for i in levels:
        if i <= len(ranked):
            q = torch.minimum(q, ranked[i - 1] / i)
    return q
