"""Geometry-encoding volume (IGEV) and all-pairs correlation pyramids, and their lookup around the
current estimate.

Both pyramids are 1-D along the hypothesis axis: level i averages pairs of neighbours i times.
A lookup samples ``2r + 1`` taps at ``p / 2^i + delta`` (``delta = -r..r``) with linear interpolation
and zero outside, which is what upstream's ``grid_sample(align_corners=True)`` on ``N x C x 1 x L``
tensors does; here it is a direct gather (no normalise/unnormalise round trip, so values agree to
float rounding, ~1e-6 relative).

Everything here runs in float32 with autocast off (:func:`mocha_core.precision.float32_math`), as
RAFT-Stereo and IGEV build and sample their pyramids outside autocast: the all-pairs correlation is a
matmul, which autocast would run in float16/bfloat16, and a bfloat16 lookup position is coarse: an
index of 48 is only known to 1/4 bin, a 1/4-resolution disparity of 100 px to 1/2 px.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mocha_core.checks import check_shape
from mocha_core.precision import float32_math

__all__ = ["linear_sample_1d", "GeometryEncodingVolume", "AllPairsCorrelation", "InterleavedLookup",
           "CombinedGeoEncodingVolume"]


@float32_math
def linear_sample_1d(vol: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Linear interpolation along the last axis with zero padding.

    Args:
        vol: ``N x C x L``.
        pos: ``N x K`` fractional indices (0 = first sample, L-1 = last).

    Returns:
        ``N x C x K``.

    Example:
        >>> linear_sample_1d(torch.tensor([[[0.0, 10.0]]]), torch.tensor([[-0.5, 0.25, 1.5]])).tolist()
        [[[0.0, 2.5, 5.0]]]
    """
    n, c, length = vol.shape
    x0f = pos.floor()
    w1 = pos - x0f
    x0 = x0f.long()
    x1 = x0 + 1
    w0 = (1.0 - w1) * ((x0 >= 0) & (x0 < length))
    w1 = w1 * ((x1 >= 0) & (x1 < length))
    i0 = x0.clamp(0, length - 1).unsqueeze(1).expand(n, c, -1)
    i1 = x1.clamp(0, length - 1).unsqueeze(1).expand(n, c, -1)
    return torch.gather(vol, 2, i0) * w0.unsqueeze(1) + torch.gather(vol, 2, i1) * w1.unsqueeze(1)


def _pyramid(vol: torch.Tensor, levels: int) -> list[torch.Tensor]:
    out = [vol]
    for _ in range(levels - 1):
        vol = F.avg_pool1d(vol, 2, stride=2)
        out.append(vol)
    return out


def _offsets(radius: int, ref: torch.Tensor) -> torch.Tensor:
    return torch.linspace(-radius, radius, 2 * radius + 1, device=ref.device, dtype=ref.dtype)


class GeometryEncodingVolume:
    """A ``B x C x D x H x W`` volume sampled along D around a per-pixel index.

    ``lookup(index)`` with ``index: B x 1 x H x W`` (fractional D index, e.g. a disparity at 1/4 or an
    inverse-depth bin) returns per level ``B x H x W x (C (2r+1))`` in channel-major order (c * (2r+1) + tap).
    """

    @float32_math
    def __init__(self, volume: torch.Tensor, *, levels: int = 2, radius: int = 4):
        check_shape(volume, ("B", "C", "D", "H", "W"), "volume")
        b, c, d, h, w = volume.shape
        self.shape = (b, c, d, h, w)
        self.radius = radius
        self.pyramid = _pyramid(volume.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, d), levels)  # BHW x C x D

    @float32_math
    def lookup_levels(self, index: torch.Tensor) -> list[torch.Tensor]:
        b, c, _, h, w = self.shape
        check_shape(index, (b, 1, h, w), "index")
        dx = _offsets(self.radius, index)
        idx = index.reshape(b * h * w, 1)
        return [linear_sample_1d(vol, idx / 2 ** i + dx).reshape(b, h, w, -1)  # B x H x W x C(2r+1)
                for i, vol in enumerate(self.pyramid)]


class AllPairsCorrelation:
    """Stereo all-pairs correlation ``C[b, y, x, x'] = <f_L[b, :, y, x], f_R[b, :, y, x']>`` (plain dot
    product, no 1/sqrt(C)), pooled along x'; looked up at ``x - d``.

    ``fl, fr: B x C x H x W`` (the product is taken in float32); ``lookup_levels(disp)``: ``disp: B x 1 x H x W`` ->
    per level ``B x H x W x (2r+1)``.
    """

    @float32_math
    def __init__(self, fl: torch.Tensor, fr: torch.Tensor, *, levels: int = 2, radius: int = 4):
        dims: dict[str, int] = {}
        check_shape(fl, ("B", "C", "H", "W"), "fl", dims)
        check_shape(fr, ("B", "C", "H", "W2"), "fr", dims)
        b, _, h, w = fl.shape
        corr = torch.matmul(fl.permute(0, 2, 3, 1), fr.permute(0, 2, 1, 3))  # B x H x W x W2
        self.shape = (b, h, w)
        self.radius = radius
        self.pyramid = _pyramid(corr.reshape(b * h * w, 1, fr.shape[-1]), levels)  # BHW x 1 x W2
        self.columns = torch.arange(w, device=fl.device, dtype=fl.dtype).view(1, 1, w).expand(b, h, w).reshape(-1, 1)

    @float32_math
    def lookup_levels(self, disp: torch.Tensor) -> list[torch.Tensor]:
        b, h, w = self.shape
        check_shape(disp, (b, 1, h, w), "disp")
        dx = _offsets(self.radius, disp)
        d = disp.reshape(b * h * w, 1)
        return [linear_sample_1d(vol, (self.columns - d) / 2 ** i + dx).reshape(b, h, w, -1)
                for i, vol in enumerate(self.pyramid)]


class InterleavedLookup:
    """Several pyramids looked up at one index and concatenated level by level: ``[a_0, b_0, a_1, b_1, ...]``.

    ``sources``: objects with ``lookup_levels(index) -> [B x H x W x C_l]`` per level (e.g.
    :class:`GeometryEncodingVolume`, :class:`AllPairsCorrelation`), all with the same number of levels.
    ``__call__(index)``: ``index: B x 1 x H x W`` -> ``B x sum(C) x H x W`` float32 (the update operator's input).
    """

    def __init__(self, *sources):
        self.sources = sources

    def __call__(self, index: torch.Tensor) -> torch.Tensor:
        parts: list[torch.Tensor] = []
        for level in zip(*(s.lookup_levels(index) for s in self.sources)):
            parts += level
        return torch.cat(parts, dim=-1).permute(0, 3, 1, 2).contiguous().float()  # B x CH x H x W


class CombinedGeoEncodingVolume(InterleavedLookup):
    """IGEV-Stereo's lookup: per level the geometry volume then the all-pairs correlation.

    ``__call__(disp)``: ``disp: B x 1 x H x W`` (1/4-res pixels) -> ``B x L (C+1)(2r+1) x H x W`` float32,
    channel order ``[geo_0, corr_0, geo_1, corr_1, ...]`` (162 channels for C=8, L=2, r=4).
    """

    def __init__(self, match_left: torch.Tensor, match_right: torch.Tensor, geo_volume: torch.Tensor, *,
                 levels: int = 2, radius: int = 4):
        self.geo = GeometryEncodingVolume(geo_volume.float(), levels=levels, radius=radius)
        self.corr = AllPairsCorrelation(match_left.float(), match_right.float(), levels=levels, radius=radius)
        super().__init__(self.geo, self.corr)

    @property
    def channels(self) -> int:
        c = self.geo.shape[1]
        return len(self.geo.pyramid) * (c + 1) * (2 * self.geo.radius + 1)
