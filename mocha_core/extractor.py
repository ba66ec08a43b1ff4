"""Feature networks: the instance-normalised U-decoder on a backbone, stems, matching descriptors and
the context network that initialises the recurrent state.

Input images are already normalised by the head (MoCha: ``2 I / 255 - 1``).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.backbones import build_backbone
from mocha_core.layers import Conv2x, ConvNormAct

__all__ = ["Feature", "in_stem", "MatchingDescriptor", "ResidualBlock", "ContextNetwork"]


class Feature(nn.Module):
    """Backbone + IGEV-style decoder (ConvTranspose 4x4 s2 -> IN -> LeakyReLU 0.01, concat skip, 3x3).

    With backbone channels ``c2, c4, c8, c16, c32`` (tf_efficientnetv2_l: 32, 64, 96, 224, 384) it returns
    ``[B x 2c4 x H/4 x W/4, B x 2c8 x H/8 x W/8, B x 2c16 x H/16 x W/16, B x c32 x H/32 x W/32]``
    (128 / 192 / 448 / 384 for MoCha). The last item is the raw backbone output.

    ``freeze_backbone=True`` freezes every backbone stage but keeps the stem (``conv_stem``, ``bn1``)
    trainable, as MoCha-Stereo does.
    """

    def __init__(self, backbone: str = "tf_efficientnetv2_l", *, backbone_channels=None, freeze_backbone: bool = True):
        super().__init__()
        self.backbone = build_backbone(backbone, backbone_channels)
        _, c4, c8, c16, c32 = self.backbone.channels
        self.deconv32_16 = Conv2x(c32, c16, deconv=True, norm="instance")
        self.deconv16_8 = Conv2x(c16 * 2, c8, deconv=True, norm="instance")
        self.deconv8_4 = Conv2x(c8 * 2, c4, deconv=True, norm="instance")
        self.conv4 = ConvNormAct(c4 * 2, c4 * 2, 3, stride=1, padding=1, norm="instance")
        self.channels = [c4 * 2, c8 * 2, c16 * 2, c32]
        if freeze_backbone:
            for p in self.backbone.blocks.parameters():
                p.requires_grad = False

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        _, x4, x8, x16, x32 = self.backbone(x)
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]


def in_stem(in_channels: int, out_channels: int, *, stride: int = 2) -> nn.Sequential:
    """IGEV's stem: ConvIN 3x3 (LeakyReLU 0.01), Conv 3x3 (no bias), InstanceNorm, ReLU.

    ``B x Cin x H x W -> B x Cout x H/stride x W/stride``.

    Example:
        >>> in_stem(3, 32)(torch.zeros(1, 3, 16, 16)).shape
        torch.Size([1, 32, 8, 8])
    """
    return nn.Sequential(
        ConvNormAct(in_channels, out_channels, 3, stride=stride, padding=1, norm="instance"),
        nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False),
        nn.InstanceNorm2d(out_channels), nn.ReLU())


class MatchingDescriptor(nn.Module):
    """``desc(conv(f))``: ConvIN 3x3 (LeakyReLU 0.01), then a 1x1 conv with bias.

    ``B x Cin x H x W -> B x Cout x H x W``.
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = ConvNormAct(in_channels, out_channels, 3, stride=1, padding=1, norm="instance")
        self.desc = nn.Conv2d(out_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.desc(self.conv(x))


class ResidualBlock(nn.Module):
    """RAFT's residual block: conv3x3(s) -> norm -> ReLU -> conv3x3 -> norm -> ReLU, ReLU(skip + y).

    The skip is a 1x1 strided conv + norm (``downsample.0``/``downsample.1``) when stride or width
    changes. Upstream also registers that norm as ``norm3``, so official state dicts hold it twice; the
    converter keeps the ``downsample.1`` copy, which is the one the official strict load leaves in place.
    """

    def __init__(self, in_planes: int, planes: int, *, norm: str = "batch", stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1)
        self.norm1 = _norm2d(norm, planes)
        self.norm2 = _norm2d(norm, planes)
        if stride == 1 and in_planes == planes:
            self.downsample = None
        else:
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, 1, stride=stride), _norm2d(norm, planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


def _norm2d(norm: str, ch: int) -> nn.Module:
    if norm == "batch":
        return nn.BatchNorm2d(ch)
    if norm == "instance":
        return nn.InstanceNorm2d(ch)
    if norm == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {norm!r}")


class ContextNetwork(nn.Module):
    """RAFT-Stereo's MultiBasicEncoder on the left image: per level, a hidden-state and a context map.

    7x7 conv (stride 1 for ``downsample=2``, i.e. full resolution), BN, ReLU, then residual layers
    64 -> 96 (s2) -> 128 (s2) = 1/4, 128 (s2) = 1/8, 128 (s2) = 1/16 (``widths`` = (64, 96, 128) upstream).

    Args:
        out_dims: per output head j, a tuple ``(dim_16, dim_8, dim_4)`` (upstream order); MoCha uses
            ``[(128,)*3, (128,)*3]`` for (hidden, context).
        downsample: 2 gives the 1/4 finest level.
        num_levels: 1, 2 or 3 (1/4, +1/8, +1/16).

    Input ``B x 3 x H x W``; returns ``[[head_j at 1/4 for j], [.. at 1/8], [.. at 1/16]]`` (first
    ``num_levels`` entries), each ``B x dim x h x w``.
    """

    def __init__(self, *, out_dims=((128, 128, 128), (128, 128, 128)), norm: str = "batch", downsample: int = 2,
                 num_levels: int = 3, widths=(64, 96, 128)):
        super().__init__()
        self.num_levels = num_levels
        w1, w2, w3 = widths
        self.conv1 = nn.Conv2d(3, w1, 7, stride=1 + (downsample > 2), padding=3)
        self.norm1 = _norm2d(norm, w1)
        self.layer1 = self._layer(w1, w1, norm, 1)
        self.layer2 = self._layer(w1, w2, norm, 1 + (downsample > 1))
        self.layer3 = self._layer(w2, w3, norm, 1 + (downsample > 0))
        self.layer4 = self._layer(w3, w3, norm, 2)
        self.layer5 = self._layer(w3, w3, norm, 2)
        self.outputs04 = nn.ModuleList(
            nn.Sequential(ResidualBlock(w3, w3, norm=norm), nn.Conv2d(w3, d[2], 3, padding=1)) for d in out_dims)
        self.outputs08 = nn.ModuleList(
            nn.Sequential(ResidualBlock(w3, w3, norm=norm), nn.Conv2d(w3, d[1], 3, padding=1)) for d in out_dims)
        self.outputs16 = nn.ModuleList(nn.Conv2d(w3, d[0], 3, padding=1) for d in out_dims)

    @staticmethod
    def _layer(in_ch: int, ch: int, norm: str, stride: int) -> nn.Sequential:
        return nn.Sequential(ResidualBlock(in_ch, ch, norm=norm, stride=stride),
                             ResidualBlock(ch, ch, norm=norm, stride=1))

    def forward(self, x: torch.Tensor) -> list[list[torch.Tensor]]:
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        out = [[f(x) for f in self.outputs04]]
        if self.num_levels > 1:
            y = self.layer4(x)
            out.append([f(y) for f in self.outputs08])
            if self.num_levels > 2:
                z = self.layer5(y)
                out.append([f(z) for f in self.outputs16])
        return out
