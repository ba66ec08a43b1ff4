"""IGEV's 3-D hourglass with feature-attention guidance at 1/8, 1/16, 1/32 of the image.

In MoCha the guidance at 1/8 and 1/16 is the MCA output instead of the raw left features; the module
does not care which 2-D maps it gets, only their channel counts (``guide_channels``). IGEV-MVS uses
the same module with other guide widths and a 1-channel output.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from mocha_core.layers import ConvNormAct, FeatureAtt

__all__ = ["Hourglass3D"]


def _c3(i: int, o: int, k: int = 3, s: int = 1, p: int = 1) -> ConvNormAct:
    return ConvNormAct(i, o, k, stride=s, padding=p, dim=3, norm="batch", act="leaky_relu")


def _up3(i: int, o: int) -> ConvNormAct:
    return ConvNormAct(i, o, 4, stride=2, padding=1, dim=3, transposed=True, norm="batch", act="leaky_relu")


class Hourglass3D(nn.Module):
    """Encoder-decoder over a cost volume.

    Args:
        in_channels: C of the input volume (MoCha: 8 GWC groups).
        guide_channels: channels of the guidance maps at (1/8, 1/16, 1/32) of the image, i.e. the
            volume's 1/2, 1/4, 1/8 (MoCha: 192, 448, 384).
        out_channels: output channels (MoCha: 8; IGEV-MVS: 1).

    ``forward(x, guides)``: ``x: B x C x D x H x W`` (D, H, W divisible by 8), ``guides``: 3 maps
    ``B x g_i x H/2^(i+1) x W/2^(i+1)``. Returns ``B x out x D x H x W``.
    """

    def __init__(self, *, in_channels: int = 8, guide_channels=(192, 448, 384), out_channels: int = 8):
        super().__init__()
        c = in_channels
        g8, g16, g32 = guide_channels
        self.conv1 = nn.Sequential(_c3(c, 2 * c, s=2), _c3(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_c3(2 * c, 4 * c, s=2), _c3(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_c3(4 * c, 6 * c, s=2), _c3(6 * c, 6 * c))
        self.conv3_up = _up3(6 * c, 4 * c)
        self.conv2_up = _up3(4 * c, 2 * c)
        # Upstream builds a BatchNorm here too but never applies it (bn=False); it is not created.
        self.conv1_up = ConvNormAct(2 * c, out_channels, 4, stride=2, padding=1, dim=3, transposed=True, norm=None,
                                    act=None, bias=False)
        self.agg_0 = nn.Sequential(_c3(8 * c, 4 * c, k=1, s=1, p=0), _c3(4 * c, 4 * c), _c3(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_c3(4 * c, 2 * c, k=1, s=1, p=0), _c3(2 * c, 2 * c), _c3(2 * c, 2 * c))
        self.feature_att_8 = FeatureAtt(cv_channels=2 * c, feat_channels=g8)
        self.feature_att_16 = FeatureAtt(cv_channels=4 * c, feat_channels=g16)
        self.feature_att_32 = FeatureAtt(cv_channels=6 * c, feat_channels=g32)
        self.feature_att_up_16 = FeatureAtt(cv_channels=4 * c, feat_channels=g16)
        self.feature_att_up_8 = FeatureAtt(cv_channels=2 * c, feat_channels=g8)

    def forward(self, x: torch.Tensor, guides: list[torch.Tensor]) -> torch.Tensor:
        g8, g16, g32 = guides
        conv1 = self.feature_att_8(self.conv1(x), g8)
        conv2 = self.feature_att_16(self.conv2(conv1), g16)
        conv3 = self.feature_att_32(self.conv3(conv2), g32)
        conv2 = self.agg_0(torch.cat((self.conv3_up(conv3), conv2), dim=1))
        conv2 = self.feature_att_up_16(conv2, g16)
        conv1 = self.agg_1(torch.cat((self.conv2_up(conv2), conv1), dim=1))
        conv1 = self.feature_att_up_8(conv1, g8)
        return self.conv1_up(conv1)
