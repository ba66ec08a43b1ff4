"""Learned convex ("context") upsampling of a low-resolution estimate (IGEV).

Each full-resolution pixel takes a softmax-weighted sum of the 3x3 neighbourhood (zero padded) of
its nearest low-resolution pixel. The weights come from a small decoder on the update operator's
mask features and the 1/2-resolution stem.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.layers import Conv2x
from mocha_core.precision import promote_half

__all__ = ["context_upsample", "ContextUpsampler"]


def context_upsample(low: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Convex 3x3 upsampling.

    Args:
        low: ``B x 1 x h x w`` (already multiplied by the scale factor if it is a disparity).
        weights: ``B x 9 x H x W`` summing to 1 over the 9 taps (H, W integer multiples of h, w).

    Returns:
        ``B x H x W``.

    Example:
        >>> context_upsample(torch.ones(1, 1, 2, 2), torch.full((1, 9, 8, 8), 1 / 9)).shape
        torch.Size([1, 8, 8])
    """
    b, c, h, w = low.shape
    unfolded = F.unfold(low, 3, 1, 1).reshape(b, 9 * c, h, w)  # B x 9 x h x w
    unfolded = F.interpolate(unfolded, weights.shape[2:], mode="nearest")  # B x 9 x H x W
    return (unfolded * weights).sum(1)


class ContextUpsampler(nn.Module):
    """Weights from mask features at 1/4 and the 1/2 stem: ``Conv2x`` (4x4 s2 deconv, BN + LeakyReLU 0.01,
    concat stem, 3x3) then a 4x4 s2 transposed conv to 9 taps, softmax.

    ``forward(low, mask_feat, stem_2x, scale=4)``: ``low: B x 1 x H/4 x W/4``, ``mask_feat: B x Cm x H/4 x W/4``,
    ``stem_2x: B x Cs x H/2 x W/2`` -> ``B x 1 x H x W`` (``low * scale`` upsampled; ``scale=1`` for an
    estimate that does not scale with the resolution, such as a hypothesis index); with
    ``return_logits=True`` also the ``B x 9 x H x W`` weights before the softmax.

    Official names: ``conv2x`` is MoCha's ``spx_2_gru`` and ``head`` its ``spx_gru``.
    """

    def __init__(self, *, mask_channels: int = 32, stem_channels: int = 32, norm: str = "batch"):
        super().__init__()
        self.conv2x = Conv2x(mask_channels, stem_channels, deconv=True, norm=norm)
        self.head = nn.Sequential(nn.ConvTranspose2d(2 * stem_channels, 9, 4, 2, 1))

    def forward(self, low: torch.Tensor, mask_feat: torch.Tensor, stem_2x: torch.Tensor, scale: float = 4.0,
                return_logits: bool = False):
        logits = self.head(self.conv2x(mask_feat, stem_2x))  # B x 9 x H x W
        # The weights in float32 (CUDA autocast's softmax does so, CPU's does not): bfloat16 rounds each
        # weight by up to 2^-9 of itself, which moves a 128 px disparity by up to 0.25 px.
        up = context_upsample(promote_half(low) * scale, F.softmax(promote_half(logits), 1)).unsqueeze(1)
        return (up, logits) if return_logits else up
