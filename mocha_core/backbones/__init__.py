"""Feature backbones: each returns 5 maps at 1/2, 1/4, 1/8, 1/16, 1/32 and exposes ``channels``.

``build_backbone(name)`` selects one by name; an unknown name fails at construction time.
"""

from __future__ import annotations

import torch.nn as nn

from mocha_core.backbones.efficientnetv2 import EfficientNetV2, tf_efficientnetv2_l
from mocha_core.backbones.small import SmallBackbone

__all__ = ["EfficientNetV2", "SmallBackbone", "build_backbone", "BACKBONES"]

BACKBONES = ("tf_efficientnetv2_l", "small")


def build_backbone(name: str, channels=None) -> nn.Module:
    """``"tf_efficientnetv2_l"`` (MoCha-Stereo's, timm names) or ``"small"`` (``channels`` optional)."""
    if name == "tf_efficientnetv2_l":
        return tf_efficientnetv2_l()
    if name == "small":
        return SmallBackbone(tuple(channels)) if channels else SmallBackbone()
    raise ValueError(f"unknown backbone {name!r}; expected one of {BACKBONES}")
