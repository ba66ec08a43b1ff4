"""Motif Channel Attention (MCA) and its CAMP projection: the motif half of MoCha's MCCV.

The paper's terms: MCA mines ``N_s`` motif channels from the high-passed features with learned 3x3
sliding windows; CAMP, the Channel Affinity Matrix Profile, is ``CAMP(s, c) = f_mc(s) * f(c)``, every
motif channel times every normal channel; the Motif Channel Correlation Volume (MCCV) is MCA on the
feature maps plus the correlation volume guided by CAMP. As upstream, this module returns per scale the
3-D conv of CAMP, one map per feature channel, and the heads gate their cost volumes with it
(FeatureAtt): at 1/8 and 1/16 in the hourglass (MCA for the feature maps, both heads) and at 1/4 on
the correlation volume (the MVS head's ``camp_volume``).

Per scale, with left features ``F_L`` (and right ``F_R``):

* high-pass ``HP(N) = N - boxmean3x3(sum_c N_c)``. Upstream convolves N with an all-ones
  ``C x C x 3 x 3 / 9`` kernel (its comment says "Gaussian"); that is exactly the 3x3 box mean (zero
  padding, divided by 9 including the padding) of the channel sum, subtracted from every channel.
  Computing it that way is a 1-channel box filter instead of a dense C x C conv (~30 GMAC at 1/4 of
  320x640), equal up to float rounding;
* motif map ``M = softmax_k(sw(HP(N)))``, ``sw``: 3x3 conv to ``windows`` (N_s = 4) channels, no bias;
* ``CAMP[b, k, c] = M[b, k] * X[b, c]`` viewed as a ``B x N_s x C x h x w`` volume, then Conv3d(N_s -> 1,
  3x3x3) -> InstanceNorm3d -> LeakyReLU 0.01: the 3-D conv mixes neighbouring *feature channels*.

Two upstream versions, selected by ``variant``:

* ``"v1.1"`` (repository code since 2024-11): ``N = cat(F_L, F_R)`` (sw has 2C inputs), ``X = F_L``;
* ``"v1.0"`` (the released checkpoint): ``N = F_L`` (sw has C inputs), ``X = HP(F_L)``.

Nothing here correlates the views; the output only gates cost volumes (FeatureAtt). A head builds only
the scales it reads (MoCha-Stereo never reads its 1/4 output, so that branch is not built).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.layers import ConvNormAct

__all__ = ["high_pass", "MotifChannelAttention", "VARIANTS"]

VARIANTS = ("v1.0", "v1.1")


def high_pass(x: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """``x - boxmean3x3(sum_c x_c)`` (zero padding, /9 including padding).

    With ``extra`` the channel sum runs over ``cat(x, extra)`` (as if both were one tensor) and both
    high-passed tensors are returned.

    Args:
        x: ``B x C x H x W``; extra: ``B x C' x H x W`` or None.

    Returns:
        ``B x C x H x W`` (or a pair).

    Example:
        >>> high_pass(torch.ones(1, 2, 3, 3))[0, 0, 1].tolist()  # 1 - (2 * 9) / 9 inside, zero padding at edges
        [-0.3333333730697632, -1.0, -0.3333333730697632]
    """
    s = x.sum(1, keepdim=True)
    if extra is not None:
        s = s + extra.sum(1, keepdim=True)
    low = F.avg_pool2d(s, 3, stride=1, padding=1, count_include_pad=True)  # B x 1 x H x W
    if extra is None:
        return x - low
    return x - low, extra - low


class MotifChannelAttention(nn.Module):
    """MCA's motif channels and their CAMP projection at several scales (upstream's module ``mccv``).

    Args:
        channels: dict scale name -> left feature channels C_s (e.g. ``{"8x": 192, "16x": 448}``).
        variant: ``"v1.1"`` or ``"v1.0"`` (see module docstring).
        windows: N_s, number of motif windows.

    ``forward(left, right)``: dicts name -> ``B x C_s x h_s x w_s`` (right may be None for v1.0).
    Returns dict name -> ``B x C_s x h_s x w_s``.
    """

    def __init__(self, channels: dict[str, int], *, variant: str = "v1.1", windows: int = 4):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown MCA variant {variant!r}; expected one of {VARIANTS}")
        self.variant = variant
        mul = 2 if variant == "v1.1" else 1
        self.sw = nn.ModuleDict({k: nn.Conv2d(c * mul, windows, 3, 1, 1, bias=False) for k, c in channels.items()})
        self.camp = nn.ModuleDict({k: ConvNormAct(windows, 1, 3, stride=1, padding=1, dim=3, norm="instance",
                                                  act="leaky_relu") for k in channels})

    def forward(self, left: dict[str, torch.Tensor], right: dict[str, torch.Tensor] | None = None):
        out = {}
        for k in self.sw:
            fl = left[k]
            if self.variant == "v1.1":
                hl, hr = high_pass(fl, right[k])
                motif = self.sw[k](torch.cat((hl, hr), 1))
                x = fl
            else:
                x = high_pass(fl)
                motif = self.sw[k](x)
            motif = F.softmax(motif, dim=1)  # B x N_s x h x w
            camp = motif.unsqueeze(2) * x.unsqueeze(1)  # B x N_s x C x h x w
            out[k] = self.camp[k](camp).squeeze(1)  # B x C x h x w
        return out
