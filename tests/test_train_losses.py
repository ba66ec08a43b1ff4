"""Issue 8: the training losses against hand computations, and the parts of the trainer that need no data
(OneCycle stepped per optimizer step, frozen BN, checkpoint folders and RNG states)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mocha_core.checks import ShapeError
from mocha_core.losses import mvs_sequence_loss, normalised_inverse_depth, sequence_weights, stereo_sequence_loss


def test_sequence_weights_follow_igev_adjusted_gamma():
    w = sequence_weights(22, 0.9)
    g = 0.9 ** (15 / 21)
    assert w[-1] == 1.0 and w[-2] == pytest.approx(g)
    assert w[0] == pytest.approx(0.9 ** 15)  # the first of 22 decays as much as the first of 16 with gamma
    assert sequence_weights(1) == [1.0]
    with pytest.raises(ValueError):
        sequence_weights(0)


def test_normalised_inverse_depth_endpoints_and_midpoint():
    dmin, dmax = torch.tensor([400.0]), torch.tensor([1000.0])
    mid = 2.0 / (1 / 400 + 1 / 1000)  # harmonic mean: halfway in inverse depth
    depth = torch.tensor([1000.0, 400.0, mid, 0.0]).view(1, 1, 1, 4)
    n = normalised_inverse_depth(depth, dmin, dmax).flatten()
    torch.testing.assert_close(n, torch.tensor([0.0, 1.0, 0.5, 0.0]))
    with pytest.raises(ShapeError):
        normalised_inverse_depth(depth[0], dmin, dmax)


def test_mvs_loss_is_masked_l1_of_init_plus_weighted_sequence():
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 1, 5, 7, generator=g)
    mask = torch.rand(2, 1, 5, 7, generator=g) > 0.3
    init = torch.rand(2, 1, 5, 7, generator=g)
    preds = [torch.rand(2, 1, 5, 7, generator=g) for _ in range(3)]
    loss, logs = mvs_sequence_loss(init, preds, gt, mask, gamma=0.9)
    m = mask.numpy()
    want = np.abs(init.numpy() - gt.numpy())[m].mean()
    for w, p in zip(sequence_weights(3, 0.9), preds):
        want += w * np.abs(p.numpy() - gt.numpy())[m].mean()
    assert float(loss) == pytest.approx(want, rel=1e-6)
    assert logs["n_valid"] == m.sum()
    # Pixels outside the mask do not matter.
    init2 = torch.where(mask, init, torch.full_like(init, 1e6))
    assert float(mvs_sequence_loss(init2, preds, gt, mask)[0]) == pytest.approx(float(loss), rel=1e-6)


def test_stereo_loss_smooth_l1_init_and_validity_rules():
    gt = torch.tensor([[[[10.0, 20.0, 300.0, 5.0]]]])
    valid = torch.tensor([[[[1.0, 1.0, 1.0, 0.4]]]])  # 300 >= max_disp and 0.4 < 0.5 are ignored
    init = gt + torch.tensor([[[[0.5, 3.0, 0.0, 100.0]]]])
    preds = [gt + 2.0, gt + torch.tensor([[[[1.0, -1.0, 50.0, 50.0]]]])]
    loss, logs = stereo_sequence_loss(init, preds, gt, valid, gamma=0.9, max_disp=192)
    smooth = (0.5 * 0.5 ** 2 + (3.0 - 0.5)) / 2
    w = sequence_weights(2, 0.9)
    assert float(loss) == pytest.approx(smooth + w[0] * 2.0 + w[1] * 1.0, rel=1e-6)
    assert logs["n_valid"] == 2


def test_losses_without_valid_pixels_are_zero_and_keep_the_graph():
    init = torch.rand(1, 1, 4, 4, requires_grad=True)
    none = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    for loss, _ in (mvs_sequence_loss(init, [init * 2], torch.rand(1, 1, 4, 4), none),
                    stereo_sequence_loss(init, [init * 2], torch.rand(1, 1, 4, 4), none)):
        assert float(loss.detach()) == 0.0 and not math.isnan(float(loss.detach()))
        loss.backward()
        assert init.grad is not None and float(init.grad.abs().sum()) == 0.0


def test_one_cycle_per_step_leaves_warmup_unlike_igev_mvs_per_epoch():
    from mocha_mvs.engine.config import OptimConfig

    cfg = OptimConfig()
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=cfg.lr)
    steps = 1000
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps + cfg.extra_steps,
                                                pct_start=cfg.pct_start, cycle_momentum=False, anneal_strategy="linear")
    lrs = []
    for _ in range(steps):
        lrs.append(sched.get_last_lr()[0])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(cfg.lr / 25)
    assert max(lrs) == pytest.approx(cfg.lr, rel=1e-3)  # peak reached after ~1 % of the steps
    assert lrs[-1] < 0.15 * cfg.lr  # and annealed


def test_freeze_batchnorm_modes():
    from mocha_mvs.engine.trainer import freeze_batchnorm

    net = torch.nn.Sequential(torch.nn.BatchNorm2d(2), torch.nn.BatchNorm3d(2), torch.nn.Conv2d(2, 2, 1))
    for mode, want in (("bn2d", [False, True]), ("all", [False, False]), ("none", [True, True])):
        net.train()
        freeze_batchnorm(net, mode)
        assert [net[0].training, net[1].training] == want, mode


def test_checkpoint_folders_are_atomic_pruned_and_rng_round_trips(tmp_path):
    import random

    from mocha_mvs.engine import checkpoint as ck
    from mocha_mvs.stereo import StereoConfig, build_stereo

    model = build_stereo(StereoConfig(backbone="small", backbone_channels=(16, 24, 32, 48, 64), freeze_backbone=False,
                                      max_disp=32, match_channels=32, gwc_groups=4, stem2_channels=16,
                                      stem4_channels=32, hidden_dims=(32, 32, 32), corr_radius=2, remp=False))
    torch.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002 - the global stream is the one being checkpointed
    random.seed(3)
    rng = ck.rng_state()
    expected = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / ".step_00000009.tmp-1").mkdir()  # a save cut by a kill
    for step in (1, 2, 3):
        ck.save_training_checkpoint(tmp_path, step, model, {"format": ck.STATE_FORMAT, "step": step, "rng": rng,
                                                            "config": {}}, keep_last=2)
    assert [s for s, _ in ck.list_checkpoints(tmp_path)] == [2, 3]
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step_00000002", "step_00000003"]
    state, model_file = ck.read_train_state(ck.latest_checkpoint(tmp_path))
    ck.set_rng_state(state["rng"])
    got = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    torch.testing.assert_close(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    assert got[2] == expected[2]
    from mocha_mvs.api import load_model

    assert load_model(model_file, expect_head="mocha_stereo").config.max_disp == 32
