"""Feature backbones: each returns 5 maps at 1/2, 1/4, 1/8, 1/16, 1/32 and exposes ``channels``.

``build_backbone(name)`` selects one by name; an unknown name fails at construction time.
"""

from __future__ import annotations

import torch.nn as nn

from mocha_core.backbones.efficientnetv2 import EfficientNetV2, tf_efficientnetv2_l
from mocha_core.backbones.mobilenetv2 import MobileNetV2, mobilenetv2_100
from mocha_core.backbones.small import SmallBackbone

__all__ = ["EfficientNetV2", "MobileNetV2", "SmallBackbone", "build_backbone", "BACKBONES"]

BACKBONES = ("tf_efficientnetv2_l", "small", "mobilenetv2_100", "mobilenetv2_100_timm054")


def build_backbone(name: str, channels=None) -> nn.Module:
    """``"tf_efficientnetv2_l"`` (MoCha-Stereo's, timm names), ``"small"`` (``channels`` optional), or
    IGEV-MVS's ``"mobilenetv2_100"`` (as built by timm >= 0.6: ReLU6 after the stem) and
    ``"mobilenetv2_100_timm054"`` (timm 0.5.4: no stem activation); see ``mobilenetv2.py``."""
    if name == "tf_efficientnetv2_l":
        return tf_efficientnetv2_l()
    if name in ("mobilenetv2_100", "mobilenetv2_100_timm054"):
        return mobilenetv2_100(stem_act=name == "mobilenetv2_100")
    if name == "small":
        return SmallBackbone(tuple(channels)) if channels else SmallBackbone()
    raise ValueError(f"unknown backbone {name!r}; expected one of {BACKBONES}")
