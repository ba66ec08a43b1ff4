"""REMP, the Reconstruction-Error Motif Penalty (MoCha-Stereo), as a head-agnostic refinement.

Inputs: the current full-resolution estimate ``d``, a reconstruction-error map ``E`` and the reference
image ``I``. How ``E`` is made belongs to the head (stereo: warped right image minus left image; MVS:
errors of the source views warped by depth). The network (upstream ``nets/refinement.py``):

* ``a = conv1(cat(E, I))``, ``b = conv2(d)``: 3x3 conv + BN + LeakyReLU 0.2 each (``d`` in raw units);
* ``x = UNet(conv_start(cat(a, b)))``, conv_start a dilated 3x3 (BN + ReLU);
* low-frequency vector ``L = sigmoid(1x1(relu(1x1(GAP(x)))))``, motif mask
  ``M = sigmoid(3x3(relu(3x3(3x3(x)))))``, ``y = (1 - M) L + M x``;
* ``r = final_conv(y)``; the correction is ``-relu(d + r)``, so ``d + correction = min(d, -r)``.

``forward`` returns the correction (add it to ``d``) and, with ``return_residual=True``, also ``r``.
Height and width must be divisible by 16 (the UNet halves four times and asserts equal skip sizes).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.layers import Conv2x, ConvNormAct

__all__ = ["SimpleUNet", "REMP"]


def _bnrelu(i: int, o: int, s: int = 1, dil: int = 1) -> ConvNormAct:
    return ConvNormAct(i, o, 3, stride=s, padding=dil, dilation=dil, norm="batch", act="relu")


def _up(i: int, o: int) -> Conv2x:
    return Conv2x(i, o, deconv=True, keep_concat=False, norm="batch", act="relu", mismatch="error")


def _down(i: int, o: int) -> Conv2x:
    return Conv2x(i, o, deconv=False, keep_concat=False, norm="batch", act="relu", mismatch="error")


class SimpleUNet(nn.Module):
    """DLNR's two-pass hourglass on ``B x C x H x W`` (BN + ReLU; H, W divisible by 16) -> same shape."""

    def __init__(self, *, channels: int = 32):
        super().__init__()
        self.conv1a = _bnrelu(channels, 48, 2)
        self.conv2a = _bnrelu(48, 64, 2)
        self.conv3a = _bnrelu(64, 96, 2, 2)
        self.conv4a = _bnrelu(96, 128, 2, 2)
        self.deconv4a, self.deconv3a, self.deconv2a, self.deconv1a = _up(128, 96), _up(96, 64), _up(64, 48), _up(48, 32)
        self.conv1b, self.conv2b, self.conv3b, self.conv4b = _down(32, 48), _down(48, 64), _down(64, 96), _down(96, 128)
        self.deconv4b, self.deconv3b = _up(128, 96), _up(96, 64)
        self.deconv2b, self.deconv1b = _up(64, 48), _up(48, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rem0 = x
        rem1 = x = self.conv1a(x)
        rem2 = x = self.conv2a(x)
        rem3 = x = self.conv3a(x)
        rem4 = x = self.conv4a(x)
        rem3 = x = self.deconv4a(x, rem3)
        rem2 = x = self.deconv3a(x, rem2)
        rem1 = x = self.deconv2a(x, rem1)
        rem0 = x = self.deconv1a(x, rem0)
        rem1 = x = self.conv1b(x, rem1)
        rem2 = x = self.conv2b(x, rem2)
        rem3 = x = self.conv3b(x, rem3)
        x = self.conv4b(x, rem4)
        x = self.deconv4b(x, rem3)
        x = self.deconv3b(x, rem2)
        x = self.deconv2b(x, rem1)
        return self.deconv1b(x, rem0)


def _conv_bn_lrelu(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(i, o, 3, 1, 1, bias=False), nn.BatchNorm2d(o), nn.LeakyReLU(0.2))


class REMP(nn.Module):
    """See the module docstring.

    Args:
        error_channels: channels of E (stereo: 3).
        image_channels: channels of I (3).
        channels: working width (32).

    ``forward(disp, error, image)``: ``disp: B x 1 x H x W``, ``error: B x Ce x H x W``,
    ``image: B x Ci x H x W``. Returns ``B x 1 x H x W`` correction (and ``r`` if requested).
    """

    def __init__(self, *, error_channels: int = 3, image_channels: int = 3, channels: int = 32):
        super().__init__()
        self.conv1 = _conv_bn_lrelu(error_channels + image_channels, 16)
        self.conv2 = _conv_bn_lrelu(1, 16)
        self.conv_start = _bnrelu(32, channels, 1, 2)
        self.RefinementBlock = SimpleUNet(channels=channels)
        self.LFE = nn.Sequential(nn.Conv2d(channels, channels * 2, 1), nn.ReLU(),
                                 nn.Conv2d(channels * 2, channels, 1), nn.Sigmoid())
        self.LMC = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1),
                                 nn.Conv2d(channels, channels * 2, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(channels * 2, channels, 3, padding=1), nn.Sigmoid())
        self.final_conv = nn.Conv2d(channels, 1, 3, 1, 1)

    def forward(self, disp: torch.Tensor, error: torch.Tensor, image: torch.Tensor, return_residual: bool = False):
        x = torch.cat((self.conv1(torch.cat((error, image), 1)), self.conv2(disp)), 1)  # B x 32 x H x W
        x = self.RefinementBlock(self.conv_start(x))
        low = self.LFE(F.adaptive_avg_pool2d(x, 1))  # B x C x 1 x 1
        motif = self.LMC(x)
        r = self.final_conv((1 - motif) * low + motif * x)
        correction = -F.relu(disp + r)
        return (correction, r) if return_residual else correction
