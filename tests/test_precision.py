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

from mocha_core import geometry as G
from mocha_core.lookup import AllPairsCorrelation, GeometryEncodingVolume
from mocha_core.plane_sweep import plane_sweep_correlation
from mocha_mvs.api import load_model
from mocha_mvs.engine.config import TrainConfig
from mocha_mvs.engine.tasks import MVSTask, StereoTask
from mocha_mvs.io import read_cam, read_image, read_pair
from mocha_mvs.stereo import official_disp_warp

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DTU = SHARED / "data" / "dtu_scan24"
CONES = SHARED / "data" / "middlebury_v2_4pairs" / "cones"

pytestmark = pytest.mark.skipif(not (DTU.is_dir() and CONES.is_dir()),
                                reason="../shared/data (DTU scan 24, Middlebury cones) is not present")

HALF = pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
FULL_W, FULL_H = 1600, 1152
NET_W, NET_H = 96, 64  # the networks' test size (multiples of 32, REMP's 16)
WARP_PX = 1e-3


@pytest.fixture(autouse=True)
def _one_thread():
    # Reductions are split by thread count; one thread keeps every comparison reproducible.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class Rig:
    """View 0 of scan 24 and its two best sources (pair.txt): ``K`` V x 3 x 3 at 1600x1152 (the
    IGEV-MVS test resize of 1600x1200, plain K scaling as there), ``T`` V x 4 x 4 world-to-camera (mm),
    and view 0's depth range."""

    def __init__(self):
        self.views = [0] + read_pair(DTU / "pair.txt", num_views=49).sources_of(0)[:2]
        cams = [read_cam(DTU / "cams_full" / f"{v:08d}_cam.txt") for v in self.views]
        self.K1200 = torch.as_tensor(np.stack([c.K for c in cams]), dtype=torch.float32)
        self.K = G.scale_intrinsics(self.K1200, 1.0, FULL_H / 1200, pixel_center=False)
        self.T = torch.as_tensor(np.stack([c.cam_T_world for c in cams]), dtype=torch.float32)
        self.depth_min, self.depth_max = cams[0].depth_range()

    def pairs(self, K: torch.Tensor):
        """Source-major pairs for batched warps: ``K_src, K_ref`` (V-1) x 3 x 3 and ``src_T_ref``."""
        n = K.shape[0] - 1
        return K[1:], K[:1].expand(n, 3, 3), G.relative_pose(self.T[1:], self.T[:1].expand(n, 4, 4))


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig()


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


def _camera_maths(rig: Rig) -> dict[str, torch.Tensor]:
    K4 = G.scale_intrinsics(rig.K, 0.25, 0.25)
    # The case: 1/4 of MVSNet's 640x512 training crop (1600x1200 -> 800x600 -> rows 44:556, cols 80:720).
    K_crop4 = G.scale_intrinsics(G.crop_intrinsics(G.scale_intrinsics(rig.K1200, 0.5, 0.5), 80, 44), 0.25, 0.25)
    P4 = G.projection_matrix(K4, rig.T)
    K_src, K_ref, src_T_ref = rig.pairs(rig.K)
    depth = torch.full((2, 1, 4, 5), 600.0)
    return {"P": G.projection_matrix(rig.K, rig.T), "P_crop4": G.projection_matrix(K_crop4, rig.T),
            "src_P_ref": G.relative_projection(P4[1:], P4[:1].expand(2, 4, 4)), "src_T_ref": src_T_ref,
            "ref_T_world": G.invert_pose(rig.T[:1]), "F": G.fundamental_matrix(K_ref, K_src, src_T_ref),
            "reproject": torch.cat(G.reproject_depth(depth, K_ref, K_src, src_T_ref), 1),
            "depths": G.inverse_depth_hypotheses(torch.tensor([rig.depth_min]), torch.tensor([rig.depth_max]), 48)}


@HALF
def test_camera_maths_under_autocast_are_the_float32_ones(rig, dtype):
    ref = _camera_maths(rig)
    with torch.autocast("cpu", dtype=dtype):
        got = _camera_maths(rig)
    for name, value in ref.items():
        assert got[name].dtype == torch.float32, name
        assert torch.isfinite(got[name]).all(), name
        assert torch.equal(got[name], value), f"{name}: max |diff| {float((got[name] - value).abs().max())}"


def _warps(rig: Rig, dtype: torch.dtype, reference: bool) -> dict[str, torch.Tensor]:
    """The warps at full scale, of source features rounded to ``dtype`` (what autocast's convs give),
    passed as they are or, for the ``reference``, as float32."""
    g = torch.Generator().manual_seed(0)
    K4 = G.scale_intrinsics(rig.K, 0.25, 0.25, pixel_center=False)
    K_src4, K_ref4, src_T_ref = rig.pairs(K4)
    P4 = G.projection_matrix(K4, rig.T)
    depths = G.inverse_depth_hypotheses(torch.full((2,), rig.depth_min), torch.full((2,), rig.depth_max), 8)
    feat = torch.randn(2, 4, FULL_H // 4, FULL_W // 4, generator=g).to(dtype)
    feat = feat.float() if reference else feat
    rows = torch.linspace(0.3, 0.7, FULL_H).view(1, 1, FULL_H, 1)
    depth = (rig.depth_min + (rig.depth_max - rig.depth_min) * rows).expand(2, 1, FULL_H, FULL_W)
    image = torch.rand(2, 3, FULL_H, FULL_W, generator=g)
    right = torch.rand(1, 3, 384, 1248, generator=g)
    disp = torch.linspace(0.0, 190.0, 1248).view(1, 1, 1, 1248).expand(1, 1, 384, 1248)
    return {"sweep_pose": G.plane_sweep_warp(feat, K_src4, K_ref4, src_T_ref, depths),
            "sweep_projection": G.plane_sweep_warp(feat, K_src4, K_ref4, src_T_ref, depths,
                                                   src_P_ref=G.relative_projection(P4[1:], P4[:1].expand(2, 4, 4))),
            "remp_depth_warp": G.warp_by_depth(image, rig.K[1:], rig.K[:1].expand(2, 3, 3), src_T_ref, depth)[0],
            "stereo_warp": G.stereo_warp(right, disp)[0], "stereo_remp_warp": official_disp_warp(right, disp)}


@HALF
def test_warps_sample_where_float32_does_at_full_scale(rig, dtype, monkeypatch):
    grids = Grids(monkeypatch=monkeypatch)
    ref = _warps(rig, dtype, reference=True)
    ref_px = grids.take()
    with torch.autocast("cpu", dtype=dtype):
        got = _warps(rig, dtype, reference=False)
    assert _max_px_error(ref_px, grids.take()) <= WARP_PX
    for name, value in ref.items():
        assert got[name].dtype == torch.float32 and torch.isfinite(got[name]).all(), name
        # The same float32 arithmetic on the same (half-rounded) features: equal, not just close.
        assert torch.equal(got[name], value), name


@HALF
def test_lookup_correlations_are_float32_correlations_of_the_features(rig, dtype):
    g = torch.Generator().manual_seed(0)
    fl, fr = (torch.randn(1, 32, 24, 40, generator=g).to(dtype) for _ in range(2))
    disp = torch.rand(1, 1, 24, 40, generator=g) * 30
    volume = torch.randn(1, 4, 12, 24, 40, generator=g).to(dtype)
    K_crop4 = G.scale_intrinsics(G.crop_intrinsics(G.scale_intrinsics(rig.K1200, 0.5, 0.5), 80, 44), 0.25, 0.25)
    K_src, K_ref, src_T_ref = rig.pairs(K_crop4)
    ref_desc, src_desc = (torch.randn(2, 16, 128, 160, generator=g).to(dtype) for _ in range(2))
    depths = G.inverse_depth_hypotheses(torch.full((2,), rig.depth_min), torch.full((2,), rig.depth_max), 8)

    def lookups(cast):
        corr = AllPairsCorrelation(cast(fl), cast(fr), levels=2, radius=4)
        geo = GeometryEncodingVolume(cast(volume), levels=2, radius=4)
        sweep = plane_sweep_correlation(cast(ref_desc), cast(src_desc), K_ref, K_src, src_T_ref, depths)
        return [*corr.pyramid, *corr.lookup_levels(disp), *geo.lookup_levels(disp / 3), sweep]

    ref = lookups(lambda x: x.float())
    with torch.autocast("cpu", dtype=dtype):
        got = lookups(lambda x: x)
    for a, b in zip(ref, got, strict=True):
        assert b.dtype == torch.float32 and torch.equal(a, b)


# ---------------------------------------------------------------- the networks
# Bounds on |estimate - float32's estimate| under autocast. The geometry is exact (the tests above),
# but the convolutions still run in half precision, as they should: float16 keeps 11 significant bits
# and bfloat16 8, so features, cost volumes and the updates' deltas move and the estimates with them
# (bfloat16 5 to 15 times as far). Each bound is the value measured here with one thread (run with -s to
# print it) plus a margin of 1.4x to 1.8x for other CPUs' half-precision kernels, e.g. for
# mvs-tiny-synth float16 0.177 / 0.030 mm (max / median) -> 0.25 / 0.05 mm and bfloat16
# 0.962 / 0.155 mm -> 1.5 / 0.25 mm, against 4.7 to 20 mm between neighbouring planes of the
# 48-plane sweep (before the fix: float16 1.74 / 0.22 mm, bfloat16 10.2 / 1.71 mm).
MVS_DEPTH_MM = {torch.float16: {"max": 0.25, "median": 0.05},
                torch.bfloat16: {"max": 1.5, "median": 0.25}}
# stereo-tiny-synth on cones at 96x64: float16 0.049 / 0.0015 px, bfloat16 0.360 / 0.021 px (before
# the fix the disparity came out in half precision, off by 0.107 / 0.025 and 0.799 / 0.198 px).
STEREO_DISP_PX = {torch.float16: {"max": 0.075, "median": 0.0025},
                  torch.bfloat16: {"max": 0.5, "median": 0.03}}
# Relative change of the first training step's loss (random-init tiny configs): measured mvs 8.3e-6
# (float16) and 2.0e-4 (bfloat16), stereo 3.7e-6 and 6.2e-5.
TRAIN_LOSS_REL = {("mvs", torch.float16): 1.5e-5, ("mvs", torch.bfloat16): 3e-4,
                  ("stereo", torch.float16): 6e-6, ("stereo", torch.bfloat16): 1e-4}


def _resize(image: np.ndarray, height: int, width: int) -> torch.Tensor:
    x = torch.as_tensor(image).permute(2, 0, 1)[None].float()
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)[0]


@pytest.fixture(scope="module")
def mvs_batch(rig) -> dict:
    """The real views at NET_W x NET_H (from the 400x300 quarter images) with K scaled to that size."""
    images = torch.stack([_resize(read_image(DTU / "quarter" / "images" / f"{v:08d}.png"), NET_H, NET_W) / 255
                          for v in rig.views])
    K = G.scale_intrinsics(rig.K1200, NET_W / 1600, NET_H / 1200)
    depth = torch.full((1, 1, NET_H, NET_W), 0.5 * (rig.depth_min + rig.depth_max))
    return {"images": images[None], "intrinsics": K[None], "cam_T_world": rig.T[None],
            "depth_min": torch.tensor([rig.depth_min], dtype=torch.float64),
            "depth_max": torch.tensor([rig.depth_max], dtype=torch.float64),
            "depth": depth, "mask": torch.ones_like(depth, dtype=torch.bool)}


@pytest.fixture(scope="module")
def stereo_batch() -> dict:
    """Middlebury cones (rows 37:337 of 450x375) at NET_W x NET_H, disparity scaled with the width."""
    left, right = (_resize(read_image(CONES / name)[37:337], NET_H, NET_W)[None] for name in ("im2.png", "im6.png"))
    disp = torch.as_tensor(read_image(CONES / "disp2.png")[37:337, :, 0]).float()[None, None] / 4
    disp = F.interpolate(disp, size=(NET_H, NET_W), mode="nearest") * (NET_W / 450)
    return {"left": left, "right": right, "disp": disp, "valid": (disp > 0).float()}


def _mvs_forward(model, batch, dtype, grids):
    with torch.no_grad(), torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
        out = model(batch["images"], batch["intrinsics"], batch["cam_T_world"], batch["depth_min"],
                    batch["depth_max"])
    return out, grids.take(NET_H // 4)  # the plane sweep's coordinates (it samples 1/4-resolution descriptors)


def _error_stats(got: torch.Tensor, ref: torch.Tensor) -> dict[str, float]:
    err = (got.double() - ref.double()).abs()
    return {"max": float(err.max()), "median": float(err.median())}


def _within(stats: dict[str, float], bounds: dict[str, float]) -> bool:
    return all(stats[k] <= bounds[k] for k in bounds)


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
    stats = _error_stats(out.depth, ref.depth)
    print(f"\nmvs-tiny-synth {dtype}: |depth - fp32| {stats} mm")
    assert _within(stats, MVS_DEPTH_MM[dtype]), stats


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
    stats = _error_stats(out, ref)
    print(f"\nstereo-tiny-synth {dtype}: |disparity - fp32| {stats} px")
    assert _within(stats, STEREO_DISP_PX[dtype]), stats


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
