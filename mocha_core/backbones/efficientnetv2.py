"""EfficientNetV2 feature backbone with the TensorFlow ``tf_efficientnetv2_l`` layout and timm's names.

Written from the published architecture, not from timm's code. What must match timm for its
``tf_efficientnetv2_l`` weights (and for MoCha-Stereo, which uses it) to give the same features:

* TF "same" padding on strided convs: pad ``max((ceil(x/s) - 1) s + k - x, 0)`` split floor/ceil,
  so the right/bottom side gets the extra pixel. Stride-1 convs use the symmetric ``k // 2``.
* BatchNorm eps 1e-3 (TF default), SiLU everywhere, squeeze-excitation on the MBConv stages with
  ``round(0.25 * block input channels)`` reduced channels and a sigmoid gate.
* Parameter names ``conv_stem``, ``bn1``, ``blocks.{stage}.{index}.{conv|conv_exp|conv_pw|conv_dw|se.*|
  conv_pwl|bn1|bn2|bn3}``, so a timm state dict (features_only or full model, minus the head) loads
  with ``strict=False`` filtered to the stages kept.

Stage table for ``tf_efficientnetv2_l`` (type, repeats, stride, expansion, out channels, SE):
``cn 4 s1 e1 32``, ``er 7 s2 e4 64``, ``er 7 s2 e4 96``, ``ir 10 s2 e4 192 se``, ``ir 19 s1 e6 224 se``,
``ir 25 s2 e6 384 se``, ``ir 7 s1 e6 640 se``; stem 32 channels, stride 2.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["EfficientNetV2", "TF_EFFICIENTNETV2_L", "tf_efficientnetv2_l", "Conv2dSame", "select_timm_state"]

BN_EPS_TF = 1e-3

# (block type, repeats, first stride, expansion ratio, out channels, SE ratio)
TF_EFFICIENTNETV2_L = (
    ("cn", 4, 1, 1, 32, 0.0),
    ("er", 7, 2, 4, 64, 0.0),
    ("er", 7, 2, 4, 96, 0.0),
    ("ir", 10, 2, 4, 192, 0.25),
    ("ir", 19, 1, 6, 224, 0.25),
    ("ir", 25, 2, 6, 384, 0.25),
    ("ir", 7, 1, 6, 640, 0.25),
)


def _same_pad(x: int, k: int, s: int, d: int = 1) -> int:
    return max((math.ceil(x / s) - 1) * s + (k - 1) * d + 1 - x, 0)


class Conv2dSame(nn.Conv2d):
    """Conv2d with TensorFlow "SAME" padding computed from the input size (the smaller half left/top)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ih, iw = x.shape[-2:]
        ph = _same_pad(ih, self.kernel_size[0], self.stride[0], self.dilation[0])
        pw = _same_pad(iw, self.kernel_size[1], self.stride[1], self.dilation[1])
        if ph or pw:
            x = F.pad(x, [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2])
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


def _conv(in_ch: int, out_ch: int, k: int, stride: int = 1, groups: int = 1) -> nn.Conv2d:
    if stride > 1:
        return Conv2dSame(in_ch, out_ch, k, stride=stride, padding=0, groups=groups, bias=False)
    return nn.Conv2d(in_ch, out_ch, k, stride=1, padding=k // 2, groups=groups, bias=False)


def _bn(ch: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(ch, eps=BN_EPS_TF)


class SqueezeExcite(nn.Module):
    """``x * sigmoid(expand(silu(reduce(mean_hw(x)))))``; x: ``B x C x H x W``."""

    def __init__(self, channels: int, *, reduced: int):
        super().__init__()
        self.conv_reduce = nn.Conv2d(channels, reduced, 1, bias=True)
        self.conv_expand = nn.Conv2d(reduced, channels, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x.mean((2, 3), keepdim=True)
        s = self.conv_expand(F.silu(self.conv_reduce(s)))
        return x * torch.sigmoid(s)


class ConvBnAct(nn.Module):
    """``cn`` block: kxk conv -> BN -> SiLU, residual when shapes allow."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, *, k: int = 3):
        super().__init__()
        self.conv = _conv(in_ch, out_ch, k, stride)
        self.bn1 = _bn(out_ch)
        self.has_skip = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.silu(self.bn1(self.conv(x)))
        return y + x if self.has_skip else y


class EdgeResidual(nn.Module):
    """``er`` block (fused MBConv): kxk expansion conv -> BN -> SiLU -> 1x1 projection -> BN."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, *, exp: int, k: int = 3):
        super().__init__()
        mid = in_ch * exp
        self.conv_exp = _conv(in_ch, mid, k, stride)
        self.bn1 = _bn(mid)
        self.conv_pwl = nn.Conv2d(mid, out_ch, 1, bias=False)
        self.bn2 = _bn(out_ch)
        self.has_skip = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv_pwl(F.silu(self.bn1(self.conv_exp(x)))))
        return y + x if self.has_skip else y


class InvertedResidual(nn.Module):
    """``ir`` block (MBConv): 1x1 expansion -> BN/SiLU -> depthwise kxk -> BN/SiLU -> SE -> 1x1 -> BN."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, *, exp: int, se_ratio: float, k: int = 3):
        super().__init__()
        mid = in_ch * exp
        self.conv_pw = nn.Conv2d(in_ch, mid, 1, bias=False)
        self.bn1 = _bn(mid)
        self.conv_dw = _conv(mid, mid, k, stride, groups=mid)
        self.bn2 = _bn(mid)
        # SE width is relative to the block input, not the expanded width (EfficientNetV2 convention).
        self.se = SqueezeExcite(mid, reduced=max(1, int(round(in_ch * se_ratio)))) if se_ratio > 0 else nn.Identity()
        self.conv_pwl = nn.Conv2d(mid, out_ch, 1, bias=False)
        self.bn3 = _bn(out_ch)
        self.has_skip = stride == 1 and in_ch == out_ch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.silu(self.bn1(self.conv_pw(x)))
        y = F.silu(self.bn2(self.conv_dw(y)))
        y = self.bn3(self.conv_pwl(self.se(y)))
        return y + x if self.has_skip else y


class EfficientNetV2(nn.Module):
    """EfficientNetV2 trunk returning the outputs of selected stages.

    Args:
        arch: stage table (see ``TF_EFFICIENTNETV2_L``).
        stem_channels: output channels of the stride-2 stem.
        num_stages: how many stages to build (MoCha-Stereo uses the first 6).
        out_stages: groups of consecutive stage indices; the output of the last stage of each group is
            returned. MoCha's default ``((0,), (1,), (2,), (3, 4), (5,))`` gives 1/2, 1/4, 1/8, 1/16, 1/32.

    Input ``B x 3 x H x W`` (already normalised by the caller); returns a list of ``B x C_i x H/s_i x W/s_i``.
    ``channels`` lists the C_i.
    """

    def __init__(self, arch=TF_EFFICIENTNETV2_L, *, stem_channels: int = 32, num_stages: int = 6,
                 out_stages=((0,), (1,), (2,), (3, 4), (5,))):
        super().__init__()
        self.conv_stem = _conv(3, stem_channels, 3, stride=2)
        self.bn1 = _bn(stem_channels)
        stages = []
        in_ch = stem_channels
        out_ch_per_stage = []
        for kind, repeats, stride, exp, out_ch, se in arch[:num_stages]:
            blocks = []
            for i in range(repeats):
                s = stride if i == 0 else 1
                if kind == "cn":
                    blocks.append(ConvBnAct(in_ch, out_ch, s))
                elif kind == "er":
                    blocks.append(EdgeResidual(in_ch, out_ch, s, exp=exp))
                elif kind == "ir":
                    blocks.append(InvertedResidual(in_ch, out_ch, s, exp=exp, se_ratio=se))
                else:
                    raise ValueError(f"unknown block type {kind!r}")
                in_ch = out_ch
            stages.append(nn.Sequential(*blocks))
            out_ch_per_stage.append(out_ch)
        self.blocks = nn.Sequential(*stages)
        self.out_stages = tuple(tuple(g) for g in out_stages)
        self.channels = [out_ch_per_stage[g[-1]] for g in self.out_stages]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = F.silu(self.bn1(self.conv_stem(x)))
        outs = []
        for group in self.out_stages:
            for s in group:
                x = self.blocks[s](x)
            outs.append(x)
        return outs


def tf_efficientnetv2_l(num_stages: int = 6) -> EfficientNetV2:
    """The ``tf_efficientnetv2_l`` trunk as MoCha-Stereo uses it (stages 0-5, outputs at 1/2..1/32)."""
    return EfficientNetV2(TF_EFFICIENTNETV2_L, stem_channels=32, num_stages=num_stages)


def select_timm_state(model: EfficientNetV2, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The entries of a timm ``tf_efficientnetv2_*`` state dict (full model or ``features_only``) that
    ``model`` holds: the stem and the stages it builds. The classifier head (``conv_head``, ``bn2``,
    ``classifier``) and unbuilt stages are dropped; every kept name and shape must match, and none of
    the model's tensors may be missing, so the result loads with ``strict=True``.

    Raises:
        KeyError / ValueError naming the first missing tensor or wrong shape.
    """
    ours = model.state_dict()
    n_stages = len(model.blocks)
    out = {}
    for k, v in state.items():
        if k.startswith("blocks."):
            if int(k.split(".")[1]) >= n_stages:
                continue
        elif not k.startswith(("conv_stem.", "bn1.")):
            continue
        if k not in ours:
            raise KeyError(f"timm tensor {k!r} has no counterpart in this backbone")
        if tuple(v.shape) != tuple(ours[k].shape):
            raise ValueError(f"timm tensor {k!r} has shape {tuple(v.shape)}, expected {tuple(ours[k].shape)}")
        out[k] = v
    missing = [k for k in ours if k not in out and not k.endswith("num_batches_tracked")]
    if missing:
        raise KeyError(f"the timm state dict lacks {missing[0]!r} ({len(missing)} in all)")
    return out
