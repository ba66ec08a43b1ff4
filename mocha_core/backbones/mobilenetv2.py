"""MobileNetV2 feature backbone with timm's ``mobilenetv2_100`` layout and parameter names (IGEV-MVS's).

Written from the published architecture (Sandler et al. 2018) and timm's naming, not from timm's code.
What must agree with timm for IGEV-MVS weights to give the same features:

* stem: 3x3 conv stride 2, 3 -> 32, no bias, ``bn1`` (eps 1e-5). timm >= 0.6 builds ``bn1`` as a
  BatchNorm with a ReLU6 inside, timm 0.5.4 as a plain BatchNorm (its ReLU6 is a separate ``act1``).
  IGEV-MVS applies ``conv_stem`` and ``bn1`` and not ``act1``, so its network depends on the timm
  version; ``stem_act=True`` is the timm >= 0.6 network, ``False`` the timm 0.5.4 one. The state dicts
  are identical.
* stage 0: depthwise-separable block (``conv_dw`` 3x3 + ``bn1`` + ReLU6, ``conv_pw`` 1x1 + ``bn2``, no
  activation, no skip because 32 != 16);
* stages 1-6: inverted residuals (``conv_pw`` 1x1 expand x6 + ``bn1`` + ReLU6, ``conv_dw`` 3x3 (stride
  on the first block of a stage) + ``bn2`` + ReLU6, ``conv_pwl`` 1x1 + ``bn3``), identity skip when the
  stride is 1 and the width does not change; symmetric padding 1 (not TF "same").

Stage table (repeats, stride, out channels): ds 1 s1 16 | ir 2 s2 24 | ir 3 s2 32 | ir 4 s2 64 |
ir 3 s1 96 | ir 3 s2 160 | ir 1 s1 320. The 320-channel stage is not built (IGEV-MVS never runs it).
Outputs after stages 0, 1, 2, 4, 5: 16 @ 1/2, 24 @ 1/4, 32 @ 1/8, 96 @ 1/16, 160 @ 1/32.
"""

from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["MobileNetV2", "MOBILENETV2_100", "mobilenetv2_100"]

# (block type, repeats, first stride, expansion, out channels); the 320-channel last stage is dropped.
MOBILENETV2_100 = (
    ("ds", 1, 1, 1, 16),
    ("ir", 2, 2, 6, 24),
    ("ir", 3, 2, 6, 32),
    ("ir", 4, 2, 6, 64),
    ("ir", 3, 1, 6, 96),
    ("ir", 3, 2, 6, 160),
)

# Stage indices whose outputs are the 1/2, 1/4, 1/8, 1/16, 1/32 maps.
_TAPS = (0, 1, 2, 4, 5)


class DepthwiseSeparable(nn.Module):
    """``conv_dw`` 3x3 -> ``bn1`` -> ReLU6 -> ``conv_pw`` 1x1 -> ``bn2`` (+ skip when shapes allow)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv_dw = nn.Conv2d(in_ch, in_ch, 3, stride, 1, groups=in_ch, bias=False)
        self.bn1 = nn.BatchNorm2d(in_ch)
        self.conv_pw = nn.Conv2d(in_ch, out_ch, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.has_skip = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv_pw(torch.nn.functional.relu6(self.bn1(self.conv_dw(x)))))
        return x + y if self.has_skip else y


class InvertedResidual(nn.Module):
    """``conv_pw`` (expand) -> ``bn1`` -> ReLU6 -> ``conv_dw`` -> ``bn2`` -> ReLU6 -> ``conv_pwl`` -> ``bn3``."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, *, expansion: int):
        super().__init__()
        mid = in_ch * expansion
        self.conv_pw = nn.Conv2d(in_ch, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv_dw = nn.Conv2d(mid, mid, 3, stride, 1, groups=mid, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv_pwl = nn.Conv2d(mid, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.has_skip = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        relu6 = torch.nn.functional.relu6
        y = relu6(self.bn1(self.conv_pw(x)))
        y = relu6(self.bn2(self.conv_dw(y)))
        y = self.bn3(self.conv_pwl(y))
        return x + y if self.has_skip else y


class MobileNetV2(nn.Module):
    """Input ``B x 3 x H x W`` (normalised); returns 5 maps ``B x C_i x H/2^(i+1) x W/2^(i+1)``.

    Parameter names: ``conv_stem``, ``bn1``, ``blocks.{stage}.{index}.*`` (timm's).

    Args:
        stem_act: apply ReLU6 after the stem BatchNorm (timm >= 0.6 behaviour inside IGEV-MVS);
            False reproduces timm 0.5.4 (see the module docstring).

    Example:
        >>> [f.shape[1] for f in MobileNetV2()(torch.zeros(1, 3, 64, 64))]
        [16, 24, 32, 96, 160]
    """

    def __init__(self, stages=MOBILENETV2_100, *, stem_channels: int = 32, stem_act: bool = True):
        super().__init__()
        self.stem_act = stem_act
        self.conv_stem = nn.Conv2d(3, stem_channels, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(stem_channels)
        blocks = []
        in_ch = stem_channels
        for kind, repeats, stride, expansion, out_ch in stages:
            layers = []
            for i in range(repeats):
                s = stride if i == 0 else 1
                if kind == "ds":
                    layers.append(DepthwiseSeparable(in_ch, out_ch, s))
                else:
                    layers.append(InvertedResidual(in_ch, out_ch, s, expansion=expansion))
                in_ch = out_ch
            blocks.append(nn.Sequential(*layers))
        self.blocks = nn.Sequential(*blocks)
        self.channels = [stages[i][4] for i in _TAPS]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.bn1(self.conv_stem(x))
        if self.stem_act:
            x = torch.nn.functional.relu6(x)
        outs = []
        for i, stage in enumerate(self.blocks):
            x = stage(x)
            if i in _TAPS:
                outs.append(x)
        return outs


def mobilenetv2_100(stem_act: bool = True) -> MobileNetV2:
    """timm's ``mobilenetv2_100`` up to its 160-channel stage (width multiplier 1.0)."""
    return MobileNetV2(MOBILENETV2_100, stem_channels=32, stem_act=stem_act)
