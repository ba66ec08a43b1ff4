"""Convolution / normalisation / activation blocks shared by every network in the project.

The upstream codes mix activations per file (LeakyReLU 0.01 in the IGEV-style blocks, ReLU in the
REMP UNet, LeakyReLU 0.2 in REMP's first convs, SiLU in the EfficientNet backbone), so the activation
and the normalisation are always explicit arguments here, never a module-wide default.

Attribute names (``conv``, ``bn``, ``conv1``/``conv2``, ``feat_att``) follow the IGEV/MoCha layout so
that official state dicts map onto these modules with few renames.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.precision import autocast_off, promote_half

__all__ = ["make_activation", "make_norm", "Conv3d", "ConvTranspose3d", "ConvNormAct", "Conv2x", "FeatureAtt"]


def _cpu_autocast(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and torch.is_autocast_enabled("cpu")


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` (same parameters and state-dict keys) that runs in float32 under CPU autocast.

    oneDNN's bfloat16 Conv3d on CPUs with AVX512_BF16 (torch 2.13.0+cpu) returns a non-finite weight
    gradient in most calls and has corrupted the heap (``../shared/repro/bf16_conv3d_grad.py``); which
    kernel runs depends on the CPU, so no lower-precision 3-D convolution runs on the CPU at all: its
    input is promoted and autocast is off inside, so forward and backward are the float32 kernels.
    CUDA autocast is untouched (cuDNN's float16/bfloat16 convolutions).

    Example:
        >>> with torch.autocast("cpu", dtype=torch.bfloat16):
        ...     Conv3d(2, 3, 3, padding=1)(torch.zeros(1, 2, 4, 4, 4)).dtype
        torch.float32
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _cpu_autocast(x):
            with autocast_off("cpu"):
                return super().forward(promote_half(x))
        return super().forward(x)


class ConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` that runs in float32 under CPU autocast, for the reason of :class:`Conv3d`."""

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if _cpu_autocast(x):
            with autocast_off("cpu"):
                return super().forward(promote_half(x), output_size)
        return super().forward(x, output_size)


def make_activation(act: str | None, negative_slope: float = 0.01) -> nn.Module:
    """``"leaky_relu"`` (slope ``negative_slope``), ``"relu"``, ``"silu"``, ``"sigmoid"``, ``"tanh"`` or None."""
    if act is None or act == "none":
        return nn.Identity()
    if act == "leaky_relu":
        return nn.LeakyReLU(negative_slope)
    if act == "relu":
        return nn.ReLU()
    if act == "silu":
        return nn.SiLU()
    if act == "sigmoid":
        return nn.Sigmoid()
    if act == "tanh":
        return nn.Tanh()
    raise ValueError(f"unknown activation {act!r}")


def make_norm(norm: str | None, channels: int, dim: int = 2, eps: float = 1e-5) -> nn.Module | None:
    """``"batch"`` (BatchNorm), ``"instance"`` (InstanceNorm without affine parameters or running
    statistics, as upstream: it adds no state-dict entries) or None."""
    if norm is None or norm == "none":
        return None
    if norm == "batch":
        return (nn.BatchNorm2d if dim == 2 else nn.BatchNorm3d)(channels, eps=eps)
    if norm == "instance":
        return (nn.InstanceNorm2d if dim == 2 else nn.InstanceNorm3d)(channels, eps=eps)
    raise ValueError(f"unknown norm {norm!r}")


class ConvNormAct(nn.Module):
    """Conv (bias-free unless no norm) -> norm -> activation.

    ``dim=2``: input ``B x C x H x W``; ``dim=3``: ``B x C x D x H x W``. ``transposed=True`` uses a
    ConvTranspose (weights stored ``in x out x k...``, PyTorch's layout). A batch norm is stored as
    ``bn`` (upstream name); an instance norm has no parameters, so its attribute name is free.

    Example:
        >>> ConvNormAct(3, 8, 3, stride=2, padding=1, norm="instance")(torch.zeros(1, 3, 8, 8)).shape
        torch.Size([1, 8, 4, 4])
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, *, stride=1, padding=1, dilation=1,
                 dim: int = 2, transposed: bool = False, norm: str | None = "batch", act: str | None = "leaky_relu",
                 negative_slope: float = 0.01, bias: bool | None = None, groups: int = 1):
        super().__init__()
        if dim == 2:
            cls = nn.ConvTranspose2d if transposed else nn.Conv2d
        elif dim == 3:
            cls = ConvTranspose3d if transposed else Conv3d
        else:
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        use_bias = (norm is None or norm == "none") if bias is None else bias
        self.conv = cls(in_channels, out_channels, kernel_size, stride=stride, padding=padding, dilation=dilation,
                        bias=use_bias, groups=groups)
        n = make_norm(norm, out_channels, dim)
        if norm == "batch":
            self.bn = n
        else:
            self.norm = n
        self.act = make_activation(act, negative_slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        n = self.bn if hasattr(self, "bn") else self.norm
        if n is not None:
            x = n(x)
        return self.act(x)


class Conv2x(nn.Module):
    """Strided conv (or 4x4 transposed conv) to the skip's resolution, concat the skip, 3x3 conv.

    ``x``: ``B x Cin x h x w``, ``rem``: ``B x Cout x H x W`` with H = 2h (up) or h/2 (down).
    Returns ``B x (2 Cout if keep_concat else Cout) x H x W``.

    ``mismatch="resize"`` nearest-resizes ``conv1(x)`` to ``rem`` when sizes differ (IGEV's
    ``Conv2x``); ``"error"`` raises instead (DLNR's UNet asserts equal sizes).

    Example:
        >>> Conv2x(16, 8, deconv=True, norm="instance")(torch.zeros(1, 16, 4, 4), torch.zeros(1, 8, 8, 8)).shape
        torch.Size([1, 16, 8, 8])
    """

    def __init__(self, in_channels: int, out_channels: int, *, deconv: bool = False, dim: int = 2,
                 keep_concat: bool = True, norm: str = "batch", act: str = "leaky_relu", negative_slope: float = 0.01,
                 mismatch: str = "resize"):
        super().__init__()
        kernel = 4 if deconv else 3
        self.conv1 = ConvNormAct(in_channels, out_channels, kernel, stride=2, padding=1, dim=dim, transposed=deconv,
                                 norm=norm, act=act, negative_slope=negative_slope)
        mul = 2 if keep_concat else 1
        self.conv2 = ConvNormAct(out_channels * 2, out_channels * mul, 3, stride=1, padding=1, dim=dim, norm=norm,
                                 act=act, negative_slope=negative_slope)
        self.mismatch = mismatch

    def forward(self, x: torch.Tensor, rem: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        if x.shape[2:] != rem.shape[2:]:
            if self.mismatch == "error":
                raise ValueError(f"Conv2x: upsampled {tuple(x.shape)} does not match the skip {tuple(rem.shape)}")
            x = F.interpolate(x, size=rem.shape[2:], mode="nearest")
        return self.conv2(torch.cat((x, rem), 1))


class FeatureAtt(nn.Module):
    """Excite a cost volume with a 2-D guidance map (IGEV's FeatureAtt): ``cv * sigmoid(a(feat))``.

    ``cv``: ``B x Ccv x D x H x W``; ``feat``: ``B x Cfeat x H x W``. The weight is broadcast over D.
    """

    def __init__(self, *, cv_channels: int, feat_channels: int):
        super().__init__()
        self.feat_att = nn.Sequential(
            ConvNormAct(feat_channels, feat_channels // 2, 1, stride=1, padding=0, norm="batch", act="leaky_relu"),
            nn.Conv2d(feat_channels // 2, cv_channels, 1))

    def forward(self, cv: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.feat_att(feat)).unsqueeze(2) * cv
