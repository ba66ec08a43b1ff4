"""Issue 18 (DDP), the parts that need no process group: where torchrun's ranks are placed, the explicit
process-group timeout, and which BatchNorm layers ``freeze_bn`` freezes after a SyncBatchNorm conversion.

The GPUs are simulated (``torch.cuda.is_available`` / ``device_count`` monkeypatched) and
``init_process_group`` is recorded instead of called, so these run on any CPU.
"""

from __future__ import annotations

import datetime
from pathlib import Path

import pytest
import torch
from torch import nn

from mocha_core.batchnorm import batchnorm_origin, convert_sync_batchnorm, freeze_batchnorm
from mocha_mvs.engine import distributed
from mocha_mvs.engine.distributed import context_from_env, setup_distributed
from mocha_mvs.errors import MochaInputError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def gpus(monkeypatch):
    """``gpus(n)``: torch sees ``n`` CUDA GPUs for the rest of the test."""

    def see(n: int) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: n > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: n)

    return see


def _torchrun(rank: int, world: int, local_rank: int) -> dict[str, str]:
    return {"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(local_rank)}


def test_each_rank_runs_on_the_gpu_of_its_local_rank(gpus):
    gpus(4)
    # Two nodes of four GPUs: global rank 5 is the second process of the second node.
    for name in ("cuda", "auto"):
        ctx = context_from_env(name, _torchrun(5, 8, 1))
        assert ctx.device == torch.device("cuda", 1), name
        assert (ctx.rank, ctx.world_size, ctx.local_rank, ctx.is_main, ctx.distributed) == (5, 8, 1, False, True)
    assert [context_from_env("cuda", _torchrun(r, 4, r)).device.index for r in range(4)] == [0, 1, 2, 3]
    assert context_from_env("cpu", _torchrun(1, 2, 1)).device == torch.device("cpu")
    # One process without torchrun: `cuda` is GPU 0 and an explicit GPU is honoured.
    assert context_from_env("cuda", {}).device == torch.device("cuda", 0)
    assert context_from_env("cuda:3", {}).device == torch.device("cuda", 3)
    assert not context_from_env("cuda:3", {}).distributed


def test_placement_reads_the_process_environment(gpus, monkeypatch):
    gpus(2)
    for key, value in _torchrun(1, 2, 1).items():
        monkeypatch.setenv(key, value)
    assert context_from_env("auto").device == torch.device("cuda", 1)


def test_placements_that_would_share_or_miss_a_gpu_are_one_line_errors(gpus):
    gpus(2)
    with pytest.raises(MochaInputError, match=r"--device cuda:1 under 2 processes would put every rank on that GPU"):
        context_from_env("cuda:1", _torchrun(0, 2, 0))
    with pytest.raises(MochaInputError, match="WORLD_SIZE=2 without LOCAL_RANK"):
        context_from_env("auto", {"RANK": "1", "WORLD_SIZE": "2"})
    with pytest.raises(MochaInputError, match="LOCAL_RANK=2 but torch sees 2 GPUs"):
        context_from_env("cuda", _torchrun(2, 3, 2))
    with pytest.raises(MochaInputError, match="RANK='one': expected an integer"):
        context_from_env("cpu", {"RANK": "one", "WORLD_SIZE": "2", "LOCAL_RANK": "0"})
    with pytest.raises(MochaInputError, match="expected 0 <= RANK < WORLD_SIZE"):
        context_from_env("cpu", _torchrun(2, 2, 0))
    gpus(0)
    # CPU ranks need no GPU index: gloo without LOCAL_RANK is fine.
    assert context_from_env("auto", {"RANK": "1", "WORLD_SIZE": "2"}).device == torch.device("cpu")


def test_the_process_group_gets_the_backend_device_and_explicit_timeout(gpus, monkeypatch):
    calls = []
    monkeypatch.setattr(distributed.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(distributed.dist, "init_process_group", lambda **kw: calls.append(("init", kw)))
    monkeypatch.setattr(torch.cuda, "set_device", lambda dev: calls.append(("set_device", dev)))
    for key, value in _torchrun(1, 2, 1).items():
        monkeypatch.setenv(key, value)
    gpus(2)
    ctx = setup_distributed("cuda", timeout_min=7)
    assert ctx.device == torch.device("cuda", 1)
    assert calls == [("set_device", torch.device("cuda", 1)),
                     ("init", {"backend": "nccl", "timeout": datetime.timedelta(minutes=7)})]
    calls.clear()
    setup_distributed("cpu", timeout_min=0.5)
    assert calls == [("init", {"backend": "gloo", "timeout": datetime.timedelta(seconds=30)})]
    calls.clear()
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key)
    assert not setup_distributed("cpu").distributed and calls == []  # one process: no process group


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
