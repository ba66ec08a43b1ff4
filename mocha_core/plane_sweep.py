"""Multi-view plane-sweep correlation with per-pixel view weights (IGEV-MVS / IterMVS style).

For each source view ``v``: its descriptors are warped onto the reference view at every depth
hypothesis (:func:`mocha_core.geometry.plane_sweep_warp`) and correlated group-wise with the
reference descriptors (:func:`mocha_core.volumes.groupwise_correlation`), giving ``C_v``. A small
network turns ``C_v`` into a per-pixel weight ``w_v`` (max over depth of a softmax over depth), and
the views are aggregated as ``sum_v w_v C_v / (sum_v w_v + 1e-5)``, summed in source order as
upstream does (the 1e-5 is added first).

Memory: the warped source features of one view are ``C x D x H x W`` (1.4 GB for 48 channels, 64
hypotheses at 1/4 of 1600x1152). They are only needed inside the correlation, so the hypotheses are
processed in chunks of ``depth_chunk`` planes; every output element is computed by the same
operations as without chunking.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from mocha_core.checks import check_shape
from mocha_core.geometry import plane_sweep_warp
from mocha_core.layers import ConvNormAct
from mocha_core.precision import float32_math
from mocha_core.volumes import groupwise_correlation

__all__ = ["plane_sweep_correlation", "PixelViewWeight", "ViewWeightedAggregation"]


@float32_math
def plane_sweep_correlation(ref: torch.Tensor, src: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor,
                            src_T_ref: torch.Tensor, depths: torch.Tensor, num_groups: int = 1,
                            depth_chunk: int = 8, src_P_ref: torch.Tensor | None = None) -> torch.Tensor:
    """Group-wise correlation of the reference with one source view over fronto-parallel planes.

    Args:
        ref: ``B x C x H x W`` reference descriptors.
        src: ``B x C x H x W`` source descriptors (same resolution; K_src must match it).
        K_ref, K_src: ``B x 3 x 3`` at the descriptors' resolution.
        src_T_ref: ``B x 4 x 4`` reference-camera to source-camera transform.
        depths: ``B x D`` plane depths.
        num_groups: G (IGEV-MVS: 1, i.e. the channel mean).
        depth_chunk: planes warped at a time (memory only; the result does not depend on it).
        src_P_ref: optional ``B x 4 x 4`` ``P_src @ inv(P_ref)``, passed to
            :func:`~mocha_core.geometry.plane_sweep_warp` (IGEV-MVS's float32 arithmetic).

    Returns:
        ``B x G x D x H x W``; zero where the warped point falls outside the source image. Float32 for
        float16/bfloat16 descriptors, with autocast off: the warp's coordinates need it, and the update
        operator reads these values through the lookup (the convolutions on the volume follow autocast).

    Example:
        >>> K = torch.tensor([[[8.0, 0, 4], [0, 8, 4], [0, 0, 1]]])
        >>> f = torch.rand(1, 4, 8, 8)
        >>> plane_sweep_correlation(f, f, K, K, torch.eye(4)[None], torch.tensor([[1.0, 2.0, 3.0]])).shape
        torch.Size([1, 1, 3, 8, 8])
    """
    dims: dict[str, int] = {}
    check_shape(ref, ("B", "C", "H", "W"), "ref", dims)
    check_shape(src, ("B", "C", "H", "W"), "src", dims)
    check_shape(depths, ("B", "D"), "depths", dims)
    b, _, h, w = ref.shape
    d = depths.shape[1]
    out = ref.new_empty(b, num_groups, d, h, w)
    ref5 = ref.unsqueeze(2)  # B x C x 1 x H x W
    for d0 in range(0, d, max(1, depth_chunk)):
        d1 = min(d, d0 + max(1, depth_chunk))
        # B x C x d x H x W
        warped = plane_sweep_warp(src, K_src, K_ref, src_T_ref, depths[:, d0:d1], src_P_ref=src_P_ref)
        out[:, :, d0:d1] = groupwise_correlation(warped, ref5.expand_as(warped), num_groups)
    return out


class PixelViewWeight(nn.Module):
    """Per-pixel visibility weight of one source view from its correlation volume (IterMVS/IGEV-MVS).

    ``3x3 conv (G -> 16, no bias) -> ReLU -> 1x1 conv (16 -> 1)`` on every depth slice, softmax over
    depth, max over depth. Upstream names: ``conv.0.conv``, ``conv.1``.

    ``forward(corr: B x G x D x H x W) -> B x 1 x H x W`` (values in (1/D, 1]). The slices are run
    ``depth_chunk`` at a time (a 16-channel map per slice is the largest tensor here).
    """

    def __init__(self, *, num_groups: int = 1, hidden: int = 16, depth_chunk: int = 8):
        super().__init__()
        self.depth_chunk = depth_chunk
        self.conv = nn.Sequential(
            ConvNormAct(num_groups, hidden, 3, stride=1, padding=1, norm=None, act="relu", bias=False),
            nn.Conv2d(hidden, 1, 1, stride=1, padding=0))

    def forward(self, corr: torch.Tensor) -> torch.Tensor:
        check_shape(corr, ("B", "G", "D", "H", "W"), "corr")
        b, g, d, h, w = corr.shape
        x = corr.permute(0, 2, 1, 3, 4)  # B x D x G x H x W
        logits = corr.new_empty(b, d, h, w)
        step = max(1, self.depth_chunk)
        for d0 in range(0, d, step):
            d1 = min(d, d0 + step)
            part = x[:, d0:d1].reshape(b * (d1 - d0), g, h, w)  # (B d) x G x H x W
            logits[:, d0:d1] = self.conv(part).view(b, d1 - d0, h, w)
        return torch.softmax(logits, dim=1).max(dim=1, keepdim=True)[0]


class ViewWeightedAggregation:
    """Running ``sum_v w_v C_v / (1e-5 + sum_v w_v)`` over source views (no parameters).

    ``add(corr: B x G x D x H x W, weight: B x 1 x H x W)`` for each view in order, then
    ``result() -> B x G x D x H x W``.
    """

    def __init__(self, *, eps: float = 1e-5):
        self.total = None
        self.weight_sum = eps

    def add(self, corr: torch.Tensor, weight: torch.Tensor) -> None:
        w = weight.unsqueeze(1)  # B x 1 x 1 x H x W
        self.total = corr * w if self.total is None else self.total + corr * w
        self.weight_sum = self.weight_sum + w

    def result(self) -> torch.Tensor:
        if self.total is None:
            raise ValueError("no source view was added")
        return self.total / self.weight_sum
