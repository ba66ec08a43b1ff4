"""A small CPU-trainable backbone with the same output contract as :class:`EfficientNetV2`.

Five stride-2 steps (1/2 .. 1/32), each a strided 3x3 conv followed by ``depth`` residual 3x3 blocks,
BatchNorm + SiLU. Around 0.3 M parameters with the default widths, so a stereo or MVS head built on it
trains on a laptop CPU; it has no pretrained weights and is not meant to reproduce published numbers.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from mocha_core.layers import ConvNormAct

__all__ = ["SmallBackbone"]


class _Residual(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = ConvNormAct(ch, ch, 3, stride=1, padding=1, norm="batch", act="silu")
        self.conv2 = ConvNormAct(ch, ch, 3, stride=1, padding=1, norm="batch", act=None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.silu(x + self.conv2(self.conv1(x)))


class SmallBackbone(nn.Module):
    """Input ``B x 3 x H x W`` (normalised); returns 5 maps ``B x C_i x H/2^(i+1) x W/2^(i+1)``.

    Example:
        >>> [f.shape[1] for f in SmallBackbone()(torch.zeros(1, 3, 64, 64))]
        [16, 24, 32, 48, 64]
    """

    def __init__(self, channels=(16, 24, 32, 48, 64), *, depth: int = 1):
        super().__init__()
        stages = []
        in_ch = 3
        for ch in channels:
            layers = [ConvNormAct(in_ch, ch, 3, stride=2, padding=1, norm="batch", act="silu")]
            layers += [_Residual(ch) for _ in range(depth)]
            stages.append(nn.Sequential(*layers))
            in_ch = ch
        self.blocks = nn.Sequential(*stages)
        self.channels = list(channels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for stage in self.blocks:
            x = stage(x)
            outs.append(x)
        return outs
