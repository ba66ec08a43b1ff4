"""Issue 7: the MoCha-MVS configurations build from YAML, every ablation switch is one config change that
adds exactly its component, the MVS head reuses the stereo head's blocks, and the MVS pieces (plane
sweep, view weights, reconstruction error, confidence) compute what they document."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mocha_core.geometry import plane_sweep_warp, relative_pose
from mocha_core.plane_sweep import PixelViewWeight, ViewWeightedAggregation, plane_sweep_correlation
from mocha_core.update import MultiLevelGRUUpdate, MultiLevelLSTMUpdate
from mocha_core.volumes import groupwise_correlation
from mocha_mvs import stereo
from mocha_mvs.config import apply_overrides, load_config
from mocha_mvs.errors import MochaInputError
from mocha_mvs.heads import DictRecorder
from mocha_mvs.mvs import MochaMVS, MVSConfig, confidence_from_volume, index_to_depth

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "mvs"


def _scene(b: int = 1, v: int = 3, h: int = 64, w: int = 96, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(b, v, 3, h, w, generator=g)
    K = torch.tensor([[80.0, 0, w / 2 - 0.5], [0, 80.0, h / 2 - 0.5], [0, 0, 1]]).expand(b, v, 3, 3).clone()
    E = torch.eye(4).repeat(b, v, 1, 1)
    for i in range(1, v):
        E[:, i, 0, 3] = 20.0 * (-1) ** i * ((i + 1) // 2)
    return images, K, E, torch.full((b,), 400.0, dtype=torch.float64), torch.full((b,), 900.0, dtype=torch.float64)


def _tiny(**changes) -> MVSConfig:
    cfg = load_config(MVSConfig, CONFIGS / "tiny_cpu.yaml")
    return apply_overrides(MVSConfig, cfg, [f"{k}={str(v).lower() if isinstance(v, bool) else v}"
                                            for k, v in changes.items()])


def test_yaml_configs_build():
    igev = load_config(MVSConfig, CONFIGS / "igev_mvs.yaml")
    assert igev == MVSConfig(iters=32)  # the defaults are IGEV-MVS
    full = load_config(MVSConfig, CONFIGS / "mocha_mvs.yaml")
    assert (full.mca, full.camp_volume, full.remp, full.update) == (True, True, True, "lstm")
    with torch.device("meta"):
        n_igev = sum(p.numel() for p in MochaMVS(igev).parameters())
        n_full = sum(p.numel() for p in MochaMVS(full).parameters())
        n_tiny = sum(p.numel() for p in MochaMVS(_tiny()).parameters())
    # 7,267,493 official entries minus the 2 parameters of the never-applied conv1_up BatchNorm.
    assert n_igev == 7_267_491
    assert n_full > n_igev
    assert 1_000_000 <= n_tiny <= 3_000_000


def test_ablation_switches_add_exactly_their_component():
    steps = [("mca", True, ("mccv.sw.8x.", "mccv.sw.16x.", "mccv.camp.8x.", "mccv.camp.16x.")),
             ("camp_volume", True, ("mccv.sw.4x.", "mccv.camp.4x.")),
             ("remp", True, ("REMP.",))]
    cfg = load_config(MVSConfig, CONFIGS / "igev_mvs.yaml")
    with torch.device("meta"):
        keys = set(MochaMVS(cfg).state_dict())
        for name, value, prefixes in steps:
            cfg = apply_overrides(MVSConfig, cfg, [f"{name}={str(value).lower()}"])
            new = set(MochaMVS(cfg).state_dict())
            assert keys <= new, f"+{name} removed {sorted(keys - new)[:3]}"
            added = new - keys
            assert added and all(k.startswith(prefixes) for k in added), f"+{name} added {sorted(added)[:5]}"
            keys = new
        lstm = set(MochaMVS(apply_overrides(MVSConfig, cfg, ["update=lstm"])).state_dict())
    assert {k for k in keys ^ lstm if not k.startswith("update_block.")} == set()
    assert any("lstm16.m." in k for k in lstm)  # the Mogrifier at 1/16


def test_one_implementation_of_each_block():
    mvs_model = MochaMVS(_tiny(remp=True))
    assert isinstance(mvs_model.mccv, stereo.MotifChannelAttention)
    assert isinstance(mvs_model.REMP, stereo.REMP)
    assert isinstance(mvs_model.update_block, MultiLevelLSTMUpdate)  # both heads build it with build_update
    assert isinstance(MochaMVS(_tiny(update="gru")).update_block, MultiLevelGRUUpdate)
    assert isinstance(mvs_model.cost_agg, stereo.Hourglass3D)


@pytest.mark.parametrize("changes", [{}, {"remp": True}])
def test_tiny_runs_finite(changes):
    torch.manual_seed(0)
    model = MochaMVS(_tiny(**changes)).eval()
    images, K, E, lo, hi = _scene(h=32, w=64)
    with torch.no_grad():
        out = model(images, K, E, lo, hi)
    for key in ("depth", "estimate", "confidence"):
        assert getattr(out, key).shape == (1, 1, 32, 64) and torch.isfinite(getattr(out, key)).all(), key
    assert ((out.confidence >= 0) & (out.confidence <= 1)).all()
    assert out.initial is None and out.iterations == []
    model.train()
    out = model(images[:, :2], K[:, :2], E[:, :2], lo, hi, test_mode=False)
    assert len(out.iterations) == model.config.iters
    assert out.initial.shape == (1, 1, 32, 64)
    torch.testing.assert_close(out.iterations[-1], out.estimate, rtol=0, atol=0)
    loss = sum(x.abs().mean() for x in out.iterations) + out.initial.abs().mean()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("switch,stage", [("mca", "gev/geo_volume"), ("camp_volume", "gev/corr_feature_att"),
                                          ("remp", "final"), ("update", "iter1/disp")])
def test_each_switch_changes_its_stage(switch, stage):
    """Switching a component on, with all shared weights equal, changes the stage it acts on (no dead
    switch) and nothing before it."""
    base_cfg = _tiny(mca=False, camp_volume=False, remp=False, update="gru")
    torch.manual_seed(1)
    base = MochaMVS(base_cfg).eval()
    on_cfg = apply_overrides(MVSConfig, base_cfg, [f"{switch}=lstm" if switch == "update" else f"{switch}=true"])
    torch.manual_seed(2)
    on = MochaMVS(on_cfg).eval()
    shared = {k: v for k, v in base.state_dict().items() if k in on.state_dict()
              and on.state_dict()[k].shape == v.shape}
    on.load_state_dict(shared, strict=False)
    images, K, E, lo, hi = _scene(h=32, w=64, seed=3)
    rec_a, rec_b = DictRecorder(), DictRecorder()
    with torch.no_grad():
        rec_a.record("final", base(images, K, E, lo, hi, recorder=rec_a).estimate)
        rec_b.record("final", on(images, K, E, lo, hi, recorder=rec_b).estimate)
    rec_a, rec_b = rec_a.values, rec_b.values
    torch.testing.assert_close(rec_a["corr/cost_volume"], rec_b["corr/cost_volume"], rtol=0, atol=0)
    a, b = rec_a[stage], rec_b[stage]
    assert (a - b).abs().max() > 0.1 * a.std()


def test_input_errors():
    model = MochaMVS(_tiny())
    images, K, E, lo, hi = _scene(h=32, w=64)
    with pytest.raises(MochaInputError, match="multiple of 32"):
        model(images[..., :30, :], K, E, lo, hi)
    with pytest.raises(MochaInputError, match="V >= 2"):
        model(images[:, :1], K[:, :1], E[:, :1], lo, hi)
    with pytest.raises(MochaInputError, match="do not match"):
        model(images, K[:, :2], E, lo, hi)
    with pytest.raises(MochaInputError, match="iters"):
        model(images, K, E, lo, hi, iters=0)


def test_plane_sweep_correlation_is_the_unchunked_reference():
    torch.manual_seed(0)
    b, c, h, w = 2, 8, 12, 16
    ref, src = torch.randn(b, c, h, w), torch.randn(b, c, h, w)
    K = torch.tensor([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]]).expand(b, 3, 3)
    E_ref, E_src = torch.eye(4).repeat(b, 1, 1), torch.eye(4).repeat(b, 1, 1)
    E_src[:, 0, 3] = torch.tensor([3.0, -2.0])
    E_src[:, :3, :3] = torch.tensor([[0.995, -0.0998, 0], [0.0998, 0.995, 0], [0, 0, 1.0]])
    src_T_ref = relative_pose(E_src, E_ref)
    depths = torch.linspace(50.0, 10.0, 7).expand(b, 7)
    full = groupwise_correlation(plane_sweep_warp(src, K, K, src_T_ref, depths), ref.unsqueeze(2), 2)
    for chunk in (1, 3, 7, 100):
        got = plane_sweep_correlation(ref, src, K, K, src_T_ref, depths, 2, chunk)
        assert got.shape == (b, 2, 7, h, w)
        assert torch.equal(got, full)  # chunking the planes is the same computation, bit for bit


def test_pixel_view_weight_and_aggregation():
    torch.manual_seed(0)
    pvw = PixelViewWeight(num_groups=1, hidden=16, depth_chunk=3)
    corr = torch.randn(2, 1, 10, 5, 6)
    w = pvw(corr)
    logits = pvw.conv(corr.permute(0, 2, 1, 3, 4).reshape(20, 1, 5, 6)).view(2, 10, 5, 6)
    torch.testing.assert_close(w, torch.softmax(logits, 1).max(1, keepdim=True)[0])
    assert ((w > 1 / 10 - 1e-7) & (w <= 1)).all()
    agg = ViewWeightedAggregation()
    c1, c2 = torch.randn(2, 1, 10, 5, 6), torch.randn(2, 1, 10, 5, 6)
    w1, w2 = torch.rand(2, 1, 5, 6), torch.rand(2, 1, 5, 6)
    agg.add(c1, w1)
    agg.add(c2, w2)
    expect = (c1 * w1[:, None] + c2 * w2[:, None]) / (1e-5 + w1[:, None] + w2[:, None])
    torch.testing.assert_close(agg.result(), expect)


def test_reconstruction_error_vanishes_at_the_true_depth():
    """Fronto-parallel plane at z = 100, source camera 2 units to the right: the source image is the
    reference shifted by f b / z = 2 px, so E is 0 inside the image at the true depth only."""
    torch.manual_seed(0)
    h, w, f, z = 32, 48, 100.0, 100.0
    ref = torch.rand(1, 3, h, w) * 2 - 1
    src = torch.zeros_like(ref)
    src[..., :-2] = ref[..., 2:]  # I_src(x) = I_ref(x + 2)
    images = torch.stack([ref, src], 1)
    K = torch.tensor([[f, 0, 23.5], [0, f, 15.5], [0, 0, 1]]).expand(1, 2, 3, 3)
    E = torch.eye(4).repeat(1, 2, 1, 1)
    E[0, 1, 0, 3] = -2.0
    model = MochaMVS(_tiny(remp=True))
    weights = [torch.ones(1, 1, h // 4, w // 4)]
    err = model._reconstruction_error(images, K, E, torch.full((1, 1, h, w), z), weights)
    assert err[..., :, 2:w - 4].abs().max() < 1e-4
    wrong = model._reconstruction_error(images, K, E, torch.full((1, 1, h, w), 0.8 * z), weights)
    assert wrong[..., :, 2:w - 4].abs().mean() > 0.1


def test_index_to_depth_and_confidence():
    n = torch.tensor([[[[0.0, 0.5, 1.0, -2.0]]]])
    d = index_to_depth(n, torch.tensor([400.0], dtype=torch.float64), torch.tensor([900.0], dtype=torch.float64))
    expect = 1 / (1 / 900 + torch.tensor([0.0, 0.5, 1.0]) * (1 / 400 - 1 / 900))
    torch.testing.assert_close(d[0, 0, 0, :3], expect.float())
    assert d[0, 0, 0, 3] == 0  # inverse depth <= 0: invalid, not negative
    prob = torch.softmax(torch.randn(2, 16, 3, 4), 1)
    assert torch.allclose(confidence_from_volume(prob, torch.full((2, 1, 3, 4), 7.0), radius=16),
                          torch.ones(2, 1, 3, 4))
    one_hot = torch.zeros(1, 16, 1, 1)
    one_hot[0, 5] = 1
    assert confidence_from_volume(one_hot, torch.tensor([[[[6.4]]]])).item() == 1.0
    assert confidence_from_volume(one_hot, torch.tensor([[[[8.6]]]])).item() == 0.0


def test_depth_chunk_does_not_change_the_output():
    torch.manual_seed(0)
    a = MochaMVS(_tiny(depth_chunk=32)).eval()
    b = MochaMVS(_tiny(depth_chunk=3)).eval()
    b.load_state_dict(a.state_dict())
    images, K, E, lo, hi = _scene(h=32, w=64)
    with torch.no_grad():
        out_a, out_b = a(images, K, E, lo, hi), b(images, K, E, lo, hi)
    for key in ("depth", "confidence"):
        assert torch.equal(getattr(out_a, key), getattr(out_b, key)), key
