"""Issue 18 (DDP), the parts that need no process group: which BatchNorm layers ``freeze_bn`` freezes
after a SyncBatchNorm conversion (the conversion itself needs none).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from mocha_core.batchnorm import batchnorm_origin, convert_sync_batchnorm, freeze_batchnorm

REPO = Path(__file__).resolve().parents[1]


class _Net(nn.Module):
    """A 2-D and a 3-D stage, each conv -> BatchNorm, as in the heads' feature nets and cost aggregation."""

    def __init__(self):
        super().__init__()
        self.conv2 = nn.Conv2d(2, 3, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(3)
        self.conv3 = nn.Conv3d(3, 4, 3, padding=1)
        self.bn3 = nn.BatchNorm3d(4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv2(x))
        return self.bn3(self.conv3(y[:, :, None].expand(-1, -1, 2, -1, -1).contiguous()))


def test_freeze_bn2d_still_freezes_the_former_2d_layers_after_syncbn_conversion():
    torch.manual_seed(0)
    net = convert_sync_batchnorm(_Net())
    assert isinstance(net.bn2, nn.SyncBatchNorm) and isinstance(net.bn3, nn.SyncBatchNorm)
    assert batchnorm_origin(net.bn2) is nn.BatchNorm2d and batchnorm_origin(net.bn3) is nn.BatchNorm3d
    x = torch.randn(2, 2, 4, 4)
    net.train()
    freeze_batchnorm(net, "bn2d")
    assert (net.bn2.training, net.bn3.training) == (False, True)
    # Without a process group SyncBatchNorm normalises locally, so the statistics show who trains.
    before2, before3 = net.bn2.running_mean.clone(), net.bn3.running_mean.clone()
    net(x)
    assert torch.equal(net.bn2.running_mean, before2)
    assert not torch.equal(net.bn3.running_mean, before3)
    for mode, expected in (("all", (False, False)), ("none", (True, True))):
        net.train()
        freeze_batchnorm(net, mode)
        assert (net.bn2.training, net.bn3.training) == expected, mode
    # torch's own conversion forgets the dimensionality: refusing beats freezing nothing.
    plain = nn.SyncBatchNorm.convert_sync_batchnorm(_Net())
    with pytest.raises(ValueError, match="which BatchNorm it replaced is unknown"):
        freeze_batchnorm(plain, "bn2d")
    freeze_batchnorm(plain.eval(), "all")  # `all` needs no origin
    with pytest.raises(ValueError, match="auto"):
        freeze_batchnorm(net, "auto")


def test_the_stereo_heads_own_freeze_bn_keeps_the_rule_after_conversion():
    from mocha_mvs.config import load_config
    from mocha_mvs.stereo import StereoConfig, build_stereo

    model = build_stereo(load_config(StereoConfig, str(REPO / "configs" / "stereo" / "tiny_cpu.yaml")))
    model = convert_sync_batchnorm(model)
    model.train()
    model.freeze_bn()
    layers = [(batchnorm_origin(m), m.training) for m in model.modules() if isinstance(m, nn.SyncBatchNorm)]
    assert {origin for origin, _ in layers} == {nn.BatchNorm2d, nn.BatchNorm3d}  # both kinds are there
    assert all(training is (origin is nn.BatchNorm3d) for origin, training in layers)
    assert not any(isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)) for m in model.modules())
