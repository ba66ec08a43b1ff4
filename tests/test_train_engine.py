"""Issue 8: the trainer on `mocha synth` data.

* the instant configs train and their validation metric improves, and their checkpoints load;
* a run killed with SIGKILL and resumed logs the losses of an uninterrupted run (CPU, deterministic);
* a 2-process gloo DDP run logs the losses of one process with the doubled batch (stereo), and ends
  with its weights and validation metrics (MVS, issue 18);
* validation sharded over ranks gives the metrics of one process; every trainable MVS parameter gets
  a gradient (so DDP needs no ``find_unused_parameters``);
* bad input fails before any step and overwrites nothing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.cli import main as mocha
from mocha_mvs.errors import MochaFormatError, MochaInputError

REPO = Path(__file__).resolve().parents[1]
STEREO = str(REPO / "configs" / "instant" / "stereo.yaml")
MVS = str(REPO / "configs" / "instant" / "mvs.yaml")
# Small enough for CI: 64x32 images (one 32 px block per axis for the /32 heads), 8 views, 2 scans.
SYNTH_ARGS = ["--scans", "2", "--size", "64x32", "--views", "8", "--stereo"]


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_instant")
    assert mocha(["synth", str(root), *SYNTH_ARGS]) == 0
    return root


def _records(out_dir: Path) -> list[dict]:
    with open(out_dir / "metrics.jsonl") as f:
        return [json.loads(line) for line in f]


def _losses(out_dir: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in _records(out_dir) if "loss" in r}


def _vals(out_dir: Path) -> list[dict]:
    return [r for r in _records(out_dir) if "val" in r]


def _env() -> dict:
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    return env


# Short runs for the resume and DDP tests: 32x32 stereo crops, no validation, checkpoints every 2 steps.
def _short(root: Path, out: Path, steps: int = 5) -> list[str]:
    return [f"data.root={root}", f"out_dir={out}", f"steps={steps}", "ckpt_every=2", "val_every=0",
            "data.augment.crop=[32,32]", "progress=false", "tensorboard=false", "deterministic=true", "threads=1"]


def test_instant_stereo_trains_improves_and_loads_in_mocha_stereo(synth_root, tmp_path):
    from mocha_mvs.api import load_model
    from mocha_mvs.engine.trainer import train
    from mocha_mvs.io import read_pfm

    out = tmp_path / "stereo"
    result = train(STEREO, [f"data.root={synth_root}", f"out_dir={out}", "progress=false"])
    vals = _vals(out)
    assert [v["step"] for v in vals] == [0, 10, 20]
    first, last = vals[0]["val"]["epe"], vals[-1]["val"]["epe"]
    assert last < 0.8 * first, (first, last)
    losses = _losses(out)
    assert sorted(losses) == list(range(1, 21))
    assert np.mean([losses[s] for s in range(16, 21)]) < np.mean([losses[s] for s in range(1, 6)])
    assert result["best"]["metric"] == "epe" and result["best"]["value"] <= last
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["best", "step_00000010", "step_00000020"]  # keep_last: 2
    assert (out / "tb").is_dir() or not _has_tensorboard()
    model = load_model(out / "checkpoints" / "step_00000020" / "model.safetensors", expect_head="mocha_stereo")
    assert model.config.max_disp == 32 and model.config.remp is False
    pair = synth_root / "stereo" / "scan2" / "00000000"
    disp_out = tmp_path / "disp.pfm"
    rc = mocha(["stereo", "--weights", str(out / "checkpoints" / "best" / "model.safetensors"),
                str(pair / "im0.png"), str(pair / "im1.png"), "--out", str(disp_out)])
    assert rc == 0
    disp, gt = read_pfm(disp_out), read_pfm(pair / "disp0GT.pfm")
    assert disp.shape == gt.shape and np.isfinite(disp).all()


def _has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def test_instant_mvs_trains_improves_and_loads_in_mocha_mvs(synth_root, tmp_path):
    from mocha_mvs.api import load_model
    from mocha_mvs.engine.trainer import train
    from mocha_mvs.io import read_pfm

    out = tmp_path / "mvs"
    train(MVS, [f"data.root={synth_root}", f"out_dir={out}", "progress=false"])
    vals = _vals(out)
    assert [v["step"] for v in vals] == [0, 10, 20]
    first, last = vals[0]["val"], vals[-1]["val"]
    assert last["abs_err_mm"] < 0.8 * first["abs_err_mm"], (first, last)
    # (20 steps bring the mean error from ~65 mm to ~40 mm; the shares under 2 / 4 mm are still at
    # chance level then, so they are only checked for sanity.)
    assert 0 <= last["pct_2mm"] <= last["pct_4mm"] <= 100
    model = load_model(out / "checkpoints" / "best" / "model.safetensors", expect_head="mocha_mvs")
    assert model.config.num_depths == 16
    # The synthetic test layout (scan2/images, cams, pair.txt) through `mocha mvs`.
    pred_dir = tmp_path / "mvs_out"
    rc = mocha(["mvs", "--weights", str(out / "checkpoints" / "best" / "model.safetensors"), "--scan-dir",
                str(synth_root / "scan2"), "--out", str(pred_dir), "--views", "3", "--ref-views", "0", "--no-progress"])
    assert rc == 0
    depth = read_pfm(pred_dir / "depth_est" / "00000000.pfm")
    assert depth.shape == (32, 64) and np.isfinite(depth).all() and (depth > 0).mean() > 0.9


def test_sigkill_and_resume_reproduces_the_uninterrupted_losses(synth_root, tmp_path):
    # deterministic=true is strict on the CPU (no warn_only): an op without a deterministic kernel
    # would fail these runs instead of warning while the equality happens to hold.
    import torch

    from mocha_mvs.engine.trainer import train

    ref = tmp_path / "ref"
    switch = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    train(STEREO, _short(synth_root, ref, steps=5))
    # The switch is process-wide; the run gives the caller's back.
    assert (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()) \
        == switch
    ref_losses = _losses(ref)
    assert sorted(ref_losses) == [1, 2, 3, 4, 5]

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "mocha_mvs.cli", "train", "--config", STEREO, *_short(synth_root, out, steps=5)]
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not (out / "checkpoints" / "step_00000002").is_dir():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert not (out / "checkpoints" / "step_00000004").exists()  # killed mid-run, not at the end

    rc = subprocess.run([*cmd, "--resume"], cwd=REPO, env=_env(), capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr[-2000:]
    got = _losses(out)
    assert sorted(got) == [1, 2, 3, 4, 5]  # the killed run's extra lines were dropped, none repeated
    np.testing.assert_allclose([got[s] for s in range(1, 6)], [ref_losses[s] for s in range(1, 6)], rtol=1e-5)


def _one_and_two_processes(config, common: list[str], tmp_path):
    """Train ``config`` once in one process of batch 2 and once in two gloo processes of batch 1."""
    single, ddp = tmp_path / "single", tmp_path / "ddp"
    runs = [
        [sys.executable, "-m", "mocha_mvs.cli", "train", "--config", config, *common, "batch_size=2",
         f"out_dir={single}"],
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "train_dtu.py",
         "--config", config, *common, "batch_size=1", f"out_dir={ddp}"],
    ]
    for cmd in runs:
        rc = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
        assert rc.returncode == 0, rc.stderr[-3000:]
    return single, ddp


def test_two_process_gloo_ddp_matches_one_process_with_the_doubled_batch(synth_root, tmp_path):
    # BatchNorm statistics are per process under CPU DDP (SyncBatchNorm is CUDA-only), so both runs freeze
    # every BN to compare the rest of the machinery: sharding, gradient averaging, rank-0 logging.
    common = ["freeze_bn=all", "steps=3", "val_every=0", "ckpt_every=3", "data.augment.crop=[32,32]",
              "progress=false", "tensorboard=false", "threads=1", "deterministic=true", f"data.root={synth_root}"]
    single, ddp = _one_and_two_processes(STEREO, common, tmp_path)
    a, b = _losses(single), _losses(ddp)
    assert sorted(a) == sorted(b) == [1, 2, 3]
    np.testing.assert_allclose([b[s] for s in (1, 2, 3)], [a[s] for s in (1, 2, 3)], rtol=2e-4)
    assert a[3] != a[1]  # the steps did change the weights


def test_two_process_gloo_ddp_trains_the_mvs_head_like_one_process_with_the_doubled_batch(synth_root, tmp_path):
    # As the stereo test (every BN frozen: CPU DDP keeps per-process statistics), plus validation at
    # steps 0 and 3, sharded over the two ranks. The items have different numbers of valid pixels
    # (the synthetic masks), so this also checks the pooled-mean scaling of the DDP loss.
    from safetensors.torch import load_file

    common = ["freeze_bn=all", "steps=3", "val_every=3", "ckpt_every=3", "progress=false", "tensorboard=false",
              "threads=1", "deterministic=true", f"data.root={synth_root}"]
    single, ddp = _one_and_two_processes(MVS, common, tmp_path)
    a, b = _losses(single), _losses(ddp)
    assert sorted(a) == sorted(b) == [1, 2, 3]
    np.testing.assert_allclose([b[s] for s in (1, 2, 3)], [a[s] for s in (1, 2, 3)], rtol=1e-5)
    assert a[3] != a[1]  # the steps did change the weights
    wa = load_file(single / "checkpoints" / "step_00000003" / "model.safetensors")
    wb = load_file(ddp / "checkpoints" / "step_00000003" / "model.safetensors")
    assert sorted(wa) == sorted(wb)
    # AdamW moves a weight by about lr = 1e-3 a step whatever its gradient's size, so the rounding of
    # gradients summed in another order shows at ~1e-6 (measured 1.5e-6); 1e-5 is 1 % of one step's move.
    worst = max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa if wa[k].is_floating_point())
    assert worst <= 1e-5, worst
    va, vb = _vals(single), _vals(ddp)
    assert [v["step"] for v in va] == [v["step"] for v in vb] == [0, 3]
    # Step 0: the same initial weights, so the gathered shards must give exactly one process's metrics.
    assert vb[0]["val"] == va[0]["val"]
    assert vb[1]["val"]["n_valid"] == va[1]["val"]["n_valid"]
    np.testing.assert_allclose([vb[1]["val"][k] for k in ("abs_err_mm", "median_err_mm")],
                               [va[1]["val"][k] for k in ("abs_err_mm", "median_err_mm")], rtol=1e-5)


@pytest.mark.parametrize("config", [STEREO, MVS])
def test_validation_sharded_over_ranks_gives_the_metrics_of_one_process(synth_root, tmp_path, config):
    import contextlib

    import torch

    from mocha_mvs.engine.trainer import _val_loader, in_item_order, prepare, validate_model

    run = prepare(config, [f"data.root={synth_root}", f"out_dir={tmp_path}", "data.val_max_items=5"])
    torch.manual_seed(0)
    model = run.task.build_model().eval()
    one = validate_model(run, model, contextlib.nullcontext)
    assert one["n_valid"] > 0
    indices = list(range(min(5, len(run.val_ds))))
    assert len(indices) >= 3
    for world in (2, 3):
        shards = []
        for rank in range(world):
            mine = indices[rank::world]
            items = run.task.validation_items(model, _val_loader(run, mine), run.ctx.device, contextlib.nullcontext)
            shards.append(list(zip(mine, items)))
        # Bit for bit: medians and means need every pixel, in the one-process order.
        assert run.task.summarise(in_item_order(shards[::-1])) == one, world


def test_every_trainable_mvs_parameter_gets_a_gradient(synth_root, tmp_path):
    # DDP without find_unused_parameters fails on a trainable parameter that a training forward leaves
    # without a gradient; each switch that adds or removes modules is tried. (The MobileNetV2 configs,
    # configs/mvs/igev_mvs.yaml and mocha_mvs.yaml, were checked the same way; they are too slow here.)
    import torch

    from mocha_mvs.engine.trainer import prepare

    switches = [[], ["model.update=gru"], ["model.remp=true"], ["model.mca=false", "model.camp_volume=false"],
                ["model.freeze_backbone=true"]]
    for extra in switches:
        run = prepare(MVS, [f"data.root={synth_root}", f"out_dir={tmp_path}", *extra])
        torch.manual_seed(0)
        model = run.task.build_model().train()
        items = [run.train_ds[0], run.train_ds[1]]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
        loss, _, _ = run.task.loss(model, batch, torch.device("cpu"))
        loss.backward()
        trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        assert trainable and [n for n, p in trainable if p.grad is None] == [], extra


def test_bad_inputs_fail_before_any_step_and_overwrite_nothing(synth_root, tmp_path, capsys):
    from mocha_mvs.engine.trainer import prepare

    out = tmp_path / "bad"
    base = [f"data.root={synth_root}", f"out_dir={out}"]
    with pytest.raises(MochaInputError, match="stereo dataset root not found"):
        prepare(STEREO, [*base, f"data.root={tmp_path / 'nowhere'}"])
    with pytest.raises(MochaInputError, match=r"scan7 is in the scan list but not in the dataset"):
        prepare(STEREO, [*base, "data.train_scans=[1,7]"])
    with pytest.raises(MochaInputError, match="scan 7 is in the scan list but .* does not exist"):
        prepare(MVS, [*base, "data.train_scans=[1,7]"])
    with pytest.raises(MochaFormatError, match=r"unknown key optim.'learning_rate'; accepted: lr"):
        prepare(STEREO, [*base, "optim.learning_rate=1"])
    with pytest.raises(MochaFormatError, match="unknown key 'itres'"):
        prepare(STEREO, [*base, "model.itres=3"])
    # A dataset with a missing file: copy one scan and delete one disparity map.
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(synth_root / "stereo" / "scan1", broken / "stereo" / "scan1")
    (broken / "stereo" / "scan1" / "00000003" / "disp0GT.pfm").unlink()
    with pytest.raises(MochaInputError, match="00000003/disp0GT.pfm does not exist"):
        prepare(STEREO, [*base, f"data.root={broken}", "data.train_scans=[]", "data.val_scans=[]"])
    # The DTU layout checks every file an item can read, not just the first view of each scan.
    mvs_root = tmp_path / "broken_mvs"
    shutil.copytree(synth_root / "Cameras", mvs_root / "Cameras")
    shutil.copytree(synth_root / "Rectified" / "scan1_train", mvs_root / "Rectified" / "scan1_train")
    shutil.copytree(synth_root / "Depths_raw" / "scan1", mvs_root / "Depths_raw" / "scan1")
    (mvs_root / "Depths_raw" / "scan1" / "depth_visual_0005.png").unlink()
    with pytest.raises(MochaInputError, match=r"depth_visual_0005.png does not exist \(1 files missing"):
        prepare(MVS, [*base, f"data.root={mvs_root}", "data.val_scans=[1]"])
    assert not out.exists()  # nothing was written by any failed start

    # Checkpoints of the wrong head, as init_checkpoint and as --resume; the CLI exits with status 2.
    from mocha_mvs.api import save_model
    from mocha_mvs.config import load_config
    from mocha_mvs.engine.config import TrainConfig
    from mocha_mvs.engine.tasks import make_task

    cfg = load_config(TrainConfig, STEREO, base)
    stereo_ckpt = tmp_path / "stereo.safetensors"
    save_model(stereo_ckpt, make_task(cfg, str(REPO / "configs" / "stereo" / "tiny_cpu.yaml")).build_model())
    with pytest.raises(MochaFormatError, match="is a 'mocha_stereo' checkpoint, this run trains 'mocha_mvs'"):
        prepare(MVS, [*base, f"init_checkpoint={stereo_ckpt}"])
    run_dir = tmp_path / "done"
    from mocha_mvs.engine import checkpoint as ck

    model = make_task(cfg, str(REPO / "configs" / "stereo" / "tiny_cpu.yaml")).build_model()
    state = {"format": ck.STATE_FORMAT, "step": 1, "config": {**_resolved(cfg), "out_dir": str(run_dir)}}
    ck.save_training_checkpoint(run_dir, 1, model, state, keep_last=1)
    before = sorted(str(p) for p in run_dir.rglob("*"))
    assert mocha(["train", "--config", MVS, *base, "--resume", str(run_dir / "checkpoints" / "step_00000001")]) == 2
    assert "is a 'mocha_stereo' training checkpoint" in capsys.readouterr().err
    # A fresh run into a folder holding checkpoints is refused instead of overwriting them.
    assert mocha(["train", "--config", STEREO, f"data.root={synth_root}", f"out_dir={run_dir}"]) == 2
    assert "already holds checkpoints" in capsys.readouterr().err
    assert sorted(str(p) for p in run_dir.rglob("*")) == before


def _resolved(cfg) -> dict:
    from mocha_mvs.config import config_to_dict

    return config_to_dict(cfg)


def test_freeze_bn_auto_trains_batchnorm_from_scratch_and_freezes_it_from_weights(synth_root, tmp_path):
    # Frozen statistics of a fresh network are mean 0 / variance 1 whatever the activations are, so a
    # from-scratch run with BatchNorm2d frozen trains without normalisation (issue 13's defect).
    import torch

    from mocha_mvs.checkpoints import save_checkpoint
    from mocha_mvs.engine.trainer import freeze_batchnorm, prepare

    base = [f"data.root={synth_root}", "progress=false", "tensorboard=false"]
    scratch = prepare(MVS, [*base, f"out_dir={tmp_path / 'a'}"])
    assert scratch.cfg.freeze_bn == "none"  # resolved once, into the config checkpoints carry
    model = scratch.task.build_model()
    ckpt = tmp_path / "init.safetensors"
    save_checkpoint(ckpt, model.state_dict(), scratch.task.head, scratch.task.resolved_model_dict())
    tuned = prepare(MVS, [*base, f"out_dir={tmp_path / 'b'}", f"init_checkpoint={ckpt}"])
    assert tuned.cfg.freeze_bn == "bn2d"
    assert prepare(MVS, [*base, f"out_dir={tmp_path / 'c'}", "freeze_bn=all"]).cfg.freeze_bn == "all"

    bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    item = scratch.train_ds[0]
    batch = {k: (v[None] if isinstance(v, torch.Tensor) else v) for k, v in item.items()}
    for mode, changes in (("none", True), ("bn2d", False)):
        before = bn.running_mean.clone()
        model.train()
        freeze_batchnorm(model, mode)
        with torch.no_grad():
            scratch.task.loss(model, batch, torch.device("cpu"))
        assert bool((bn.running_mean != before).any()) is changes, mode
    with pytest.raises(ValueError, match="auto"):
        freeze_batchnorm(model, "auto")


# ------------------------------------------------------------------------------- non-finite gradients
def _inject_nan_grads(monkeypatch, at_steps: set[int]):
    """From the next ``train`` call on, the gradient of the model's first parameter is NaN at the given
    steps (1-based loss calls), while the loss stays finite: what oneDNN's broken bf16 Conv3d backward
    did (issue 25)."""
    from mocha_mvs.engine import trainer

    make_task = trainer.make_task
    calls = {"n": 0}

    def patched(*args, **kwargs):
        task = make_task(*args, **kwargs)
        loss = task.loss

        def poisoned(model, batch, device):
            calls["n"] += 1
            out = loss(model, batch, device)
            if calls["n"] in at_steps:
                import torch

                p = next(model.parameters())
                handle = None

                def hook(g):
                    handle.remove()
                    return torch.full_like(g, float("nan"))

                handle = p.register_hook(hook)
            return out

        task.loss = poisoned
        return task

    monkeypatch.setattr(trainer, "make_task", patched)
    return calls


def _weights(folder: Path) -> dict:
    from mocha_mvs.checkpoints import read_checkpoint

    return read_checkpoint(folder / "model.safetensors")[0]


@pytest.mark.parametrize("precision", ["fp32", "mixed"])
def test_a_nan_gradient_skips_its_step_and_the_run_finishes_with_finite_weights(synth_root, tmp_path, monkeypatch,
                                                                                precision):
    import torch

    from mocha_mvs.engine.checkpoint import read_train_state
    from mocha_mvs.engine.trainer import train

    common = [*_short(synth_root, tmp_path / "clean", steps=4), "ckpt_every=1", "keep_last=4",
              f"precision={precision}"]
    clean = tmp_path / "clean"
    train(STEREO, common)
    poisoned = tmp_path / "poisoned"
    _inject_nan_grads(monkeypatch, {2})
    train(STEREO, [*common, f"out_dir={poisoned}"])

    recs = {r["step"]: r for r in _records(poisoned) if "loss" in r}
    clean_recs = {r["step"]: r for r in _records(clean) if "loss" in r}
    assert [recs[s]["skipped"] for s in (1, 2, 3, 4)] == [False, True, False, False]
    assert [recs[s]["skipped_steps"] for s in (1, 2, 3, 4)] == [0, 1, 1, 1]
    assert not any(r["skipped"] for r in clean_recs.values()) and clean_recs[4]["skipped_steps"] == 0
    # Up to the poisoned step the two runs are one computation: the guard touches no finite step.
    assert [recs[s]["loss"] for s in (1, 2)] == [clean_recs[s]["loss"] for s in (1, 2)]
    assert np.isfinite(recs[2]["loss"]) and not np.isfinite(recs[2]["grad_norm"])
    ckpt = poisoned / "checkpoints"
    state2, _ = read_train_state(ckpt / "step_00000002")
    state1, _ = read_train_state(ckpt / "step_00000001")
    assert state2["skipped_steps"] == 1 and read_train_state(ckpt / "step_00000004")[0]["skipped_steps"] == 1
    # The skipped step left the weights, BatchNorm statistics and AdamW's moments as step 1 did, bit for bit.
    w1, w2, w4 = (_weights(ckpt / f"step_{s:08d}") for s in (1, 2, 4))
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    m1, m2 = state1["optimizer"]["state"], state2["optimizer"]["state"]
    assert m1.keys() == m2.keys() and all(torch.equal(m1[i][k], m2[i][k]) for i in m1 for k in m1[i])
    assert all(torch.isfinite(v).all() for v in w4.values() if v.is_floating_point())
    assert any(not torch.equal(w2[k], w4[k]) for k in w2)  # and training went on after it


def test_a_resumed_run_counts_the_skips_of_the_uninterrupted_one(synth_root, tmp_path, monkeypatch):
    from mocha_mvs.engine.checkpoint import read_train_state
    from mocha_mvs.engine.trainer import train

    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    common = [*_short(synth_root, whole, steps=4), "ckpt_every=1", "keep_last=4"]
    calls = _inject_nan_grads(monkeypatch, {2, 3})
    train(STEREO, common)
    calls["n"] = 2  # the resumed run starts at step 3: its first loss call is step 3's
    train(STEREO, [*common, f"out_dir={resumed}"], resume=str(whole / "checkpoints" / "step_00000002"))
    a = {r["step"]: r for r in _records(whole) if "loss" in r}
    b = {r["step"]: r for r in _records(resumed) if "loss" in r}
    assert [a[s]["skipped_steps"] for s in (1, 2, 3, 4)] == [0, 1, 2, 2]
    assert [b[s]["skipped_steps"] for s in (3, 4)] == [2, 2] and [b[s]["loss"] for s in (3, 4)] == \
        [a[s]["loss"] for s in (3, 4)]
    for run in (whole, resumed):
        state, _ = read_train_state(run / "checkpoints" / "step_00000004")
        assert state["skipped_steps"] == 2 and state["consecutive_skips"] == 0


def test_consecutive_non_finite_steps_stop_the_run_with_one_line_naming_step_and_parameter(synth_root, tmp_path,
                                                                                            monkeypatch, capsys):
    from mocha_mvs.engine.trainer import prepare

    out = tmp_path / "diverged"
    _inject_nan_grads(monkeypatch, {2, 3, 4, 5})
    first = next(iter(prepare(STEREO, [f"data.root={synth_root}"]).task.build_model().named_parameters()))[0]
    rc = mocha(["train", "--config", STEREO, *_short(synth_root, out, steps=6), "max_consecutive_skips=3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "step 4: 3 consecutive steps skipped" in err and first in err
    recs = [r for r in _records(out) if "loss" in r]
    assert [r["step"] for r in recs] == [1, 2, 3]  # step 4 raised before it was logged
    assert not (out / "checkpoints" / "step_00000004").exists()
