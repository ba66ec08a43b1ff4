"""Issue 18, precision by design: under float16 and bfloat16 autocast (here on CPU) the camera maths,
the warps, the correlations the update operator looks up and REMP's warp run in float32, so mixed
precision changes only what the convolutions compute. With the real DTU scan 24 rig
(``../shared/data/dtu_scan24``, view 0 and its two best sources, K at the 1600x1152 test size):

* the camera maths under autocast are bit for bit the float32 ones, at full scale and at 1/4 of the
  640x512 training crop (before: float16 gave ``inf``, bfloat16 was off by up to 2639 at full scale
  and 358 at 1/4 of 640x512);
* every warp's sampling coordinates equal the float32 ones to 1e-3 px: the plane sweep at 1/4 of
  1600x1152 in both arithmetic forms, REMP's depth warp at 1600x1152 and the stereo disparity warps
  at 1248x384 (before: ``inf``/NaN in float16, errors of 8 px and 33 px in bfloat16);
* the lookup correlations (stereo all-pairs, MVS plane sweep) of half-precision features are the
  float32 correlations of those features;
* the MVS and stereo forwards and one training step of each head are finite, their plane sweeps
  sample where float32's do to 1e-3 px, and their estimates stay within the stated bounds of float32's.

The networks run on down-scaled images (K scaled with them) because half-precision convolutions are
slow on CPU (~25x float32 here); the full-scale magnitudes are the function tests' job.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mocha_mvs.api import load_model
from mocha_mvs.engine.config import TrainConfig
from mocha_mvs.engine.tasks import MVSTask, StereoTask
from mocha_mvs.testing import precision as probe
from mocha_mvs.testing.precision import (
    MVS_DEPTH_MM,
    NET_H,
    STEREO_DISP_PX,
    Rig,
    camera_maths,
    error_stats,
    lookups,
    warps,
    within,
)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DTU = SHARED / "data" / "dtu_scan24"
CONES = SHARED / "data" / "middlebury_v2_4pairs" / "cones"

pytestmark = pytest.mark.skipif(not (DTU.is_dir() and CONES.is_dir()),
                                reason="../shared/data (DTU scan 24, Middlebury cones) is not present")

HALF = pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
WARP_PX = 1e-3


@pytest.fixture(autouse=True)
def _one_thread():
    # Reductions are split by thread count; one thread keeps every comparison reproducible.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig(DTU)


class Grids:
    """Every ``grid_sample`` call's sampling coordinates, in pixels (x, y) of the sampled input, with
    that input's height (which tells a plane sweep's 1/4-resolution descriptors from an image)."""

    def __init__(self, *, monkeypatch):
        self.calls: list[tuple[int, torch.Tensor]] = []
        real = F.grid_sample

        def recording(inp, grid, *args, **kwargs):
            h, w = inp.shape[-2:]
            g = grid.detach().double()
            if kwargs.get("align_corners"):
                x, y = (g[..., 0] + 1) * (w - 1) / 2, (g[..., 1] + 1) * (h - 1) / 2
            else:
                x, y = (g[..., 0] + 1) * w / 2 - 0.5, (g[..., 1] + 1) * h / 2 - 0.5
            self.calls.append((h, torch.stack([x, y], -1)))
            return real(inp, grid, *args, **kwargs)

        monkeypatch.setattr(F, "grid_sample", recording)

    def take(self, height: int | None = None) -> list[torch.Tensor]:
        """The coordinates recorded since the last call (only those sampling inputs of ``height``)."""
        calls, self.calls = self.calls, []
        return [px for h, px in calls if height is None or h == height]


def _max_px_error(ref: list[torch.Tensor], got: list[torch.Tensor]) -> float:
    assert len(got) == len(ref)
    worst = 0.0
    for a, b in zip(ref, got, strict=True):
        assert torch.isfinite(b).all(), "non-finite sampling coordinates"
        worst = max(worst, float((a - b).abs().max()))
    return worst


@HALF
def test_camera_maths_under_autocast_are_the_float32_ones(rig, dtype):
    ref = camera_maths(rig)
    with torch.autocast("cpu", dtype=dtype):
        got = camera_maths(rig)
    for name, value in ref.items():
        assert got[name].dtype == torch.float32, name
        assert torch.isfinite(got[name]).all(), name
        assert torch.equal(got[name], value), f"{name}: max |diff| {float((got[name] - value).abs().max())}"


@HALF
def test_warps_sample_where_float32_does_at_full_scale(rig, dtype, monkeypatch):
    grids = Grids(monkeypatch=monkeypatch)
    ref = warps(rig, dtype, reference=True)
    ref_px = grids.take()
    with torch.autocast("cpu", dtype=dtype):
        got = warps(rig, dtype, reference=False)
    assert _max_px_error(ref_px, grids.take()) <= WARP_PX
    for name, value in ref.items():
        assert got[name].dtype == torch.float32 and torch.isfinite(got[name]).all(), name
        # The same float32 arithmetic on the same (half-rounded) features: equal, not just close.
        assert torch.equal(got[name], value), name


@HALF
def test_lookup_correlations_are_float32_correlations_of_the_features(rig, dtype):
    ref = lookups(rig, dtype, reference=True)
    with torch.autocast("cpu", dtype=dtype):
        got = lookups(rig, dtype, reference=False)
    for a, b in zip(ref, got, strict=True):
        assert b.dtype == torch.float32 and torch.equal(a, b)


# ---------------------------------------------------------------- the networks
# Bounds on the estimates under autocast: MVS_DEPTH_MM and STEREO_DISP_PX (mocha_mvs.testing.precision).
# Relative change of the first training step's loss (random-init tiny configs): measured mvs 8.3e-6
# (float16) and 2.0e-4 (bfloat16), stereo 3.7e-6 and 6.2e-5.
TRAIN_LOSS_REL = {("mvs", torch.float16): 1.5e-5, ("mvs", torch.bfloat16): 3e-4,
                  ("stereo", torch.float16): 6e-6, ("stereo", torch.bfloat16): 1e-4}


@pytest.fixture(scope="module")
def mvs_batch(rig) -> dict:
    """The real views at the networks' probe size with K scaled to it."""
    return probe.mvs_batch(rig, DTU)


@pytest.fixture(scope="module")
def stereo_batch() -> dict:
    """Middlebury cones at the networks' probe size."""
    return probe.stereo_batch(CONES)


def _mvs_forward(model, batch, dtype, grids):
    with torch.no_grad(), torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
        out = model(batch["images"], batch["intrinsics"], batch["cam_T_world"], batch["depth_min"],
                    batch["depth_max"])
    return out, grids.take(NET_H // 4)  # the plane sweep's coordinates (it samples 1/4-resolution descriptors)


@pytest.fixture(scope="module")
def mvs_model():
    return load_model("mvs-tiny-synth")


@HALF
def test_mvs_forward_under_autocast(mvs_model, mvs_batch, dtype, monkeypatch):
    grids = Grids(monkeypatch=monkeypatch)
    ref, ref_px = _mvs_forward(mvs_model, mvs_batch, None, grids)
    out, px = _mvs_forward(mvs_model, mvs_batch, dtype, grids)
    assert ref_px and _max_px_error(ref_px, px) <= WARP_PX
    for value in (out.estimate, out.depth, out.confidence):
        assert value.dtype == torch.float32 and torch.isfinite(value).all()
    stats = error_stats(out.depth, ref.depth)
    print(f"\nmvs-tiny-synth {dtype}: |depth - fp32| {stats} mm")
    assert within(stats, MVS_DEPTH_MM[dtype]), stats


@pytest.fixture(scope="module")
def stereo_model():
    return load_model("stereo-tiny-synth")


@HALF
def test_stereo_forward_under_autocast(stereo_model, stereo_batch, dtype):
    with torch.no_grad():
        ref = stereo_model(stereo_batch["left"], stereo_batch["right"]).estimate
        with torch.autocast("cpu", dtype=dtype):
            out = stereo_model(stereo_batch["left"], stereo_batch["right"]).estimate
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    stats = error_stats(out, ref)
    print(f"\nstereo-tiny-synth {dtype}: |disparity - fp32| {stats} px")
    assert within(stats, STEREO_DISP_PX[dtype]), stats


def _task(head: str):
    """The engine's task of a head on its tiny CPU config with REMP on (the MVS one also with IGEV-MVS's
    projection-matrix sweep and plain K scaling, so every camera path trains)."""
    if head == "mvs":
        cfg = TrainConfig(head="mocha_mvs", train_iters=2,
                          model={"remp": True, "sweep_matrices": "projection", "k_scaling": "plain"})
        return MVSTask(cfg, str(REPO / "configs" / "mvs" / "tiny_cpu.yaml"))
    return StereoTask(TrainConfig(head="mocha_stereo", train_iters=2, max_disp=64.0),
                      str(REPO / "configs" / "stereo" / "tiny_cpu.yaml"))


def _train_step(task, model, batch, dtype, grids):
    """The trainer's step (tasks' loss under autocast, backward, clipping, AdamW), fp16 without a
    GradScaler: on CPU the scaler is off, and the point is what autocast does to the forward."""
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    with torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
        loss, _, _ = task.loss(model, batch, torch.device("cpu"))
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return float(loss.detach()), grads, grids.take(NET_H // 4)


@pytest.mark.parametrize("head", ["mvs", "stereo"])
@HALF
def test_one_training_step_under_autocast(head, dtype, mvs_batch, stereo_batch, monkeypatch):
    task = _task(head)
    batch = mvs_batch if head == "mvs" else stereo_batch
    torch.manual_seed(0)
    model = task.build_model()
    grids = Grids(monkeypatch=monkeypatch)
    ref_loss, _, ref_px = _train_step(task, copy.deepcopy(model), batch, None, grids)
    loss, grads, px = _train_step(task, model, batch, dtype, grids)
    assert np.isfinite(loss) and grads and all(torch.isfinite(g).all() for g in grads)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    if head == "mvs":  # the plane sweep's coordinates (the stereo head's warps follow its estimate)
        assert ref_px and _max_px_error(ref_px, px) <= WARP_PX
    rel = abs(loss - ref_loss) / ref_loss
    print(f"\n{head} training step {dtype}: loss {loss:.6f} vs fp32 {ref_loss:.6f} (relative {rel:.2e})")
    assert rel <= TRAIN_LOSS_REL[head, dtype]


# ---------------------------------------------------------------- 3-D convolutions under CPU autocast
@pytest.mark.parametrize("cls", ["Conv3d", "ConvTranspose3d"])
def test_3d_convolutions_run_the_float32_kernels_under_cpu_autocast(cls):
    # Issue 25: oneDNN's bf16 Conv3d weight gradient was non-finite in 31 of 40 trials on an AVX512_BF16
    # CPU (../shared/repro/bf16_conv3d_grad.py, whose shapes these are). Under CPU autocast ours run the
    # float32 kernels, forward and backward, so they must equal a plain float32 layer bit for bit on
    # any CPU, and then every trial is finite wherever float32 is.
    from mocha_core import layers

    torch.manual_seed(0)
    ours = getattr(layers, cls)(8, 16, 3, padding=1, bias=False)
    plain = getattr(torch.nn, cls)(8, 16, 3, padding=1, bias=False)
    plain.load_state_dict(ours.state_dict())
    for trial in range(40):
        x = torch.randn(2, 8, 2, 8, 8, generator=torch.Generator().manual_seed(trial))
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        ours.weight.grad = plain.weight.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = ours(xa.bfloat16())  # the input a preceding bf16 layer would hand it
        assert y.dtype == torch.float32
        y.square().mean().backward()
        ref = plain(xb.bfloat16().float())
        ref.square().mean().backward()
        assert torch.equal(y, ref) and torch.equal(ours.weight.grad, plain.weight.grad), trial
        assert torch.isfinite(ours.weight.grad).all() and torch.isfinite(xa.grad).all(), trial
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=False):
        assert ours(x).dtype == torch.float32  # no autocast: the layer is nn's


@pytest.mark.parametrize("head", ["stereo", "mvs"])
def test_no_plain_3d_convolution_in_either_head(head):
    # A plain nn.Conv3d would run oneDNN's bf16 kernels under CPU autocast.
    from mocha_mvs.config import load_config
    from mocha_mvs.mvs import MochaMVS, MVSConfig
    from mocha_mvs.stereo import MochaStereo, StereoConfig

    repo = Path(__file__).resolve().parents[1]
    model_cls, cfg_cls = (MochaStereo, StereoConfig) if head == "stereo" else (MochaMVS, MVSConfig)
    for name in ("tiny_cpu", "official_v1_1" if head == "stereo" else "mocha_mvs"):
        extra = {"remp": True} if head == "mvs" else {}
        model = model_cls(load_config(cfg_cls, repo / "configs" / head / f"{name}.yaml", [f"{k}={v}" for k, v in
                                                                                         extra.items()]))
        convs = [m for m in model.modules() if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d))]
        assert len(convs) > 10, name
        assert [type(m).__module__ for m in convs] == ["mocha_core.layers"] * len(convs), name
