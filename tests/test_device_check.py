"""Issue 18: ``bench/device_check.py --device cpu --tiny``, the CPU twin of the GPU device check, so that
it cannot rot: every section passes with its figures in the JSON report, with plyfile, open3d,
trimesh and pycolmap unimportable (tests/gpu_machine.py; the GPU machine has none of them), and bad
arguments fail with one line. Issue items 3 and 4: deadlines that stop a section and let the run go
on, the report rewritten after every section, the machine's ISA flags, and the full-size timing plan
(checked here without running it)."""

from __future__ import annotations

import json
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from gpu_machine import environment

from mocha_mvs.testing.fixtures import STEREO_TOLERANCES

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "device_check.py"


@pytest.fixture(scope="module")
def dc(script):
    return script


@pytest.fixture(scope="module")
def synth(dc, tmp_path_factory):
    """The tiny scans, rendered here: the check itself must not need open3d."""
    root = tmp_path_factory.mktemp("device_check_synth") / "synth"
    dc.make_synth(root)
    return root


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """The GPU machine's missing packages (plyfile, open3d, trimesh, pycolmap) made unimportable."""
    return environment(tmp_path_factory.mktemp("blocked"))


def _check(env, out: Path, synth: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--tiny", "--out", str(out),
                           "--synth", str(synth), *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=1200)


@pytest.fixture(scope="module")
def run(synth, env, tmp_path_factory):
    """One tiny CPU run: (report, stdout)."""
    out = tmp_path_factory.mktemp("device_check") / "out"
    proc = _check(env, out, synth)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return json.loads((out / "device_check.json").read_text()), proc.stdout


def test_every_section_passes_and_is_timed(dc, run):
    report, stdout = run
    assert report["format"] == dc.FORMAT and report["ok"] is True and report["tiny"] is True
    assert report["complete"] is True and report["sections_pending"] == [] and report["running"] is None
    assert list(report["sections"]) == list(dc.SECTIONS)
    for name, section in report["sections"].items():
        assert section["ok"] is True, (name, section.get("error"), section.get("traceback"))
        assert section["seconds"] > 0 and section["cpu_seconds"] > 0 and "error" not in section, name
        assert section["deadline_s"] == dc.DEADLINES[name][0] == report["deadlines_s"][name]
        assert section["deadline_enforced"] is True and section["seconds"] < section["deadline_s"]
        assert name in stdout  # each section prints its wall time as it ends
    assert report["seconds"] >= sum(s["seconds"] for s in report["sections"].values())
    assert report["machine"]["torch"] == torch.__version__ and report["machine"]["device"] == "cpu"
    assert report["machine"]["peak_rss_gib"] > 0


def test_machine_records_the_cpu_isa(dc, run):
    m = run[0]["machine"]
    isa = m["cpu_isa"]
    if not Path("/proc/cpuinfo").is_file():
        pytest.skip("no /proc/cpuinfo here")
    assert isa["source"] == "/proc/cpuinfo" and list(isa["flags"]) == list(dc.ISA_FLAGS)
    assert all(type(v) is bool for v in isa["flags"].values())
    flags = next(ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")).split()
    assert isa["flags"]["avx2"] is ("avx2" in flags) and isa["flags"]["amx_bf16"] is ("amx_bf16" in flags)
    assert m["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and m["cpu_model"]
    assert m["onednn"]["available"] is torch.backends.mkldnn.is_available()
    assert m["onednn"]["bf16_supported"] in (True, False, None)


def test_cpu_isa_reads_the_flags_line_and_says_when_there_is_none(dc, tmp_path):
    (tmp_path / "cpuinfo").write_text("processor\t: 0\nflags\t\t: fpu sse4_2 avx avx2 avx512f amx_tile amx_bf16\n")
    flags = dc.cpu_isa(str(tmp_path / "cpuinfo"))["flags"]
    assert {k for k, v in flags.items() if v} == {"sse4_2", "avx", "avx2", "avx512f", "amx_tile", "amx_bf16"}
    assert flags["avx512_bf16"] is False and flags["amx_int8"] is False
    (tmp_path / "arm").write_text("processor\t: 0\nFeatures\t: fp asimd\n")
    got = dc.cpu_isa(str(tmp_path / "arm"))
    assert got["flags"] == {} and got["source"].startswith("unavailable: no flags line")
    assert dc.cpu_isa(str(tmp_path / "absent"))["source"].startswith("unavailable: ")


def test_fixture_sections_compare_every_stage_with_tf32_off_and_on(run):
    sections = run[0]["sections"]
    stereo, mvs = sections["stereo_fixture"], sections["igev_mvs_fixture"]
    for section in (stereo, mvs):
        assert section["reference"].startswith("tiny")
        assert set(section["runs"]) == {"tf32_off", "tf32_on"}
        for r in section["runs"].values():
            # On the CPU the rerun is the reference's arithmetic: every stage within, none over.
            assert r["within_tolerance"] is True and r["over_tolerance"] == {}
            assert r["worst_error"] <= r["worst_tolerance"]
    assert stereo["runs"]["tf32_off"]["stages"] == len(STEREO_TOLERANCES)
    assert mvs["runs"]["tf32_off"]["stages"] > 20  # the recorded stages of 2 iterations and both outputs


def test_precision_probe_is_exact_where_it_must_be_and_within_bounds(run):
    probe = run[0]["sections"]["precision_probe"]
    for dtype in ("fp16", "bf16"):
        r = probe[dtype]
        assert r["camera_maths_not_equal"] == r["warps_not_equal"] == r["lookups_not_equal"] == []
        for key in ("mvs_depth_mm", "stereo_disp_px"):
            assert r[key]["within"] is True and r[key]["finite"] is True
            assert 0 <= r[key]["median"] <= r[key]["max"] <= r[key]["bounds"]["max"]


def test_fusion_on_the_device_is_the_cpu_fusion(run):
    fusion = run[0]["sections"]["fusion"]
    exact, single = fusion["float64"], fusion["float32"]
    assert exact["worst_view_differing_pixel_fraction"] == 0
    assert exact["points_cpu"] == exact["points_device"] == exact["points_both"] > 1000
    assert exact["max_xyz_diff_mm"] <= 2e-4
    assert single["worst_view_differing_pixel_fraction"] <= 0.002


def _assert_forward_timing(t: dict, plan: dict) -> None:
    assert t["finite"] is True and len(t["runs_s"]) == plan["repeats"] and len(t["warmup_s"]) == plan["warmup"]
    assert t["median_s"] == pytest.approx(statistics.median(t["runs_s"]), abs=1e-5) and t["median_s"] > 0
    assert t["max_memory_allocated_gib"].startswith("n/a")
    assert set(t["tf32"]) == {"matmul", "cudnn"}


def test_forward_timings_have_every_size_iteration_count_and_precision(dc, run):
    sections = run[0]["sections"]
    plan = dc.timing_plan(True)
    mvs, stereo = sections["timing_mvs"], sections["timing_stereo"]
    assert (mvs["views"], mvs["iters"], mvs["repeats"]) == (3, 2, 1) and mvs["cudnn_benchmark"] is False
    assert list(mvs["sizes"]) == ["H32xW64", "H64xW64"]
    for configs in mvs["sizes"].values():
        assert list(configs) == ["tiny_cpu"] and list(configs["tiny_cpu"]) == ["fp32", "bf16", "fp16"]
        for t in configs["tiny_cpu"].values():
            _assert_forward_timing(t, plan["timing_mvs"])
    assert stereo["size"] == "H32xW64" and stereo["config"] == "tiny_cpu" and list(stereo["iters"]) == ["1", "2"]
    for timings in stereo["iters"].values():
        assert list(timings) == ["fp32"]  # half precision: the MVS twin (the same code)
        for t in timings.values():
            _assert_forward_timing(t, plan["timing_stereo"])


def test_fusion_timing_makes_its_scan_and_times_warm_runs(run):
    f = run[0]["sections"]["timing_fusion"]
    assert (f["views"], f["size"], f["backend"]) == (5, "H112xW160", "torch") and f["make_scan_s"] > 0
    d = f["modes"]["dynamic"]
    assert d["points"] > 1000 and len(d["runs_s"]) == 1 and len(d["warmup_s"]) == 1 and d["median_s"] > 0


def test_training_timings_report_the_trainers_step_times(dc, run):
    for head in ("mvs", "stereo"):
        r = run[0]["sections"][f"timing_train_{head}"]
        plan = dc.timing_plan(True)[f"timing_train_{head}"]
        assert r["steps"] == plan["steps"] == 3 and r["crop"] == dc.size_key(*plan["crop"])
        assert len(r["step_s"]) == len(r["data_s"]) == len(r["skipped"]) == 3 and all(t > 0 for t in r["step_s"])
        assert r["median_step_s"] == statistics.median(r["step_s"])
        assert r["median_step_s_after_first"] == statistics.median(r["step_s"][1:])
        assert all(type(s) is bool for s in r["skipped"]) and r["skipped_steps"] == sum(r["skipped"])
        assert r["train_wall_s"] > sum(r["step_s"]) and list(r["losses"]) == ["1", "2", "3"]


def test_resumed_mixed_precision_training_repeats_the_uninterrupted_run(run):
    for head in ("mvs", "stereo"):
        r = run[0]["sections"][f"train_resume_{head}"]
        assert r["precision"] == "bfloat16" and r["judged_steps"] == [2, 3]
        assert list(r["losses_uninterrupted"]) == ["1", "2", "3"] and list(r["losses_resumed"]) == ["2", "3"]
        assert max(r["relative_loss_diff"].values()) <= 1e-5 and r["lr_equal"] is True
        assert r["losses_uninterrupted"]["1"] != r["losses_uninterrupted"]["3"]  # the steps changed the weights


def test_full_timing_plan_is_the_published_figures_and_fits_six_minutes(dc):
    plan = dc.timing_plan(False)
    mvs, stereo, fusion = plan["timing_mvs"], plan["timing_stereo"], plan["timing_fusion"]
    assert mvs["sizes"] == [(832, 1152), (1152, 1600)] and (mvs["views"], mvs["iters"]) == (5, 32)
    assert mvs["configs"] == ["igev_mvs", "mocha_mvs"]
    assert stereo["size"] == (544, 960) and stereo["iters"] == [1, 4, 8, 16] and stereo["config"] == "official_v1_1"
    for p in (mvs, stereo):
        assert p["precisions"] == ["fp32", "bf16", "fp16"] and p["repeats"] >= 5 and p["warmup"] >= 1
    for name in mvs["configs"]:
        assert (REPO / "configs" / "mvs" / f"{name}.yaml").is_file()
    assert (REPO / "configs" / "stereo" / f"{stereo['config']}.yaml").is_file()
    assert (fusion["views"], fusion["size"]) == (49, (1152, 1600)) and fusion["warmup"] == 1
    for head in ("mvs", "stereo"):
        t = plan[f"timing_train_{head}"]
        assert t["steps"] == 20 and t["crop"] == (512, 640) and t["scans"] == "train"
        assert "precision=mixed" in t["overrides"] and (REPO / t["config"]).is_file()
        assert dc.TRAIN_SYNTH["size"] == (640, 512)  # W x H: 512x640 crops are whole frames
    full = dc.deadlines(False)
    assert set(full) == set(dc.SECTIONS) and sum(full.values()) <= 330  # 6 minutes less start-up
    assert dc.deadlines(False, 2.0, {"fusion": 7.0}) == {**{k: 2 * v for k, v in full.items()}, "fusion": 7.0}


def test_full_training_plans_are_accepted_by_the_trainer(dc, synth, tmp_path):
    """Every override of the full plans resolves (configs, the official stereo network, the synthetic
    layout, the datasets), at a crop that fits the tiny scans instead of 512x640."""
    from mocha_mvs.engine.trainer import prepare

    for head, crop in (("mvs", "data.crop=[32,64]"), ("stereo", "data.augment.crop=[32,32]")):
        plan = dc.timing_plan(False)[f"timing_train_{head}"]
        overrides = [o for o in plan["overrides"] if not o.startswith(("data.crop=", "data.augment.crop="))]
        run = prepare(str(REPO / plan["config"]), [*overrides, crop, f"data.root={synth}", "device=cpu",
                                                   f"out_dir={tmp_path / head}"])
        assert run.cfg.steps == 20 and run.cfg.train_iters == 22 and run.cfg.batch_size == 2
        assert len(run.train_ds) > 0 and len(run.val_ds) > 0
        if head == "stereo":
            assert run.task.model_config.backbone == "tf_efficientnetv2_l" and run.task.model_config.remp is True
            assert run.task.model_config.max_disp == 192
        else:
            assert run.task.model_config.mca is True and run.cfg.data.num_views == 5
    assert not any(tmp_path.iterdir())  # prepare writes nothing


def test_carried_training_scans_hold_only_what_training_reads(dc, synth, tmp_path):
    archive = tmp_path / dc.TRAIN_ARCHIVE
    n = dc.pack_scans(synth, archive)
    dc.unpack_scans(archive, tmp_path / "unpacked")
    files = sorted(p.relative_to(tmp_path / "unpacked") for p in (tmp_path / "unpacked").rglob("*") if p.is_file())
    assert len(files) == n and {f.parts[0] for f in files} == {"Cameras", "Rectified", "Depths_raw", "stereo"}
    assert {f.name for f in files if f.parts[0] == "stereo"} == set(dc.STEREO_FILES)
    assert Path("Cameras/pair.txt") in files and not any(f.parts[:2] == ("Cameras", "train") for f in files)
    from mocha_mvs.engine.trainer import prepare

    for head in ("mvs", "stereo"):  # the tiny plans read the unpacked scans as they read the rendered ones
        plan = dc.timing_plan(True)[f"timing_train_{head}"]
        run = prepare(str(REPO / plan["config"]), [*plan["overrides"], f"data.root={tmp_path / 'unpacked'}",
                                                   "device=cpu", f"out_dir={tmp_path / head}"])
        assert len(run.train_ds) > 0


def test_report_is_rewritten_after_every_section_and_deadlines_stop_sections(dc, tmp_path):
    path = tmp_path / "device_check.json"
    seen = {}

    def fine(ctx):
        ctx.figures["measured"] = 1
        ctx.save()
        seen["during"] = json.loads(path.read_text())
        return {"ok": True, "value": 1}

    def sleeps(ctx):
        ctx.figures["before_the_hang"] = 2
        try:
            time.sleep(30)
        except Exception:  # noqa: BLE001 - what a section's own handler does; the deadline must pass it
            return {"ok": True}
        return {"ok": True}

    def spins(ctx):
        while True:
            pass

    def raises(ctx):
        raise ValueError("broken")

    def after(ctx):
        seen["after"] = json.loads(path.read_text())
        return {"ok": None, "reason": "does not apply"}

    table = {"fine": fine, "sleeps": sleeps, "spins": spins, "raises": raises, "after": after}
    names = list(table)
    report = dc.Report(path, {"tiny": True}, names)
    ctx = dc.Context(device=torch.device("cpu"), tiny=True, shared=tmp_path, work=tmp_path)
    handler = signal.getsignal(signal.SIGALRM)
    t0 = time.perf_counter()
    sections = dc.run_sections(ctx, names, {"fine": 10, "sleeps": 0.3, "spins": 0.3, "raises": 10, "after": 10},
                               report, table)
    assert time.perf_counter() - t0 < 10  # neither the sleep nor the loop ran on
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) is handler

    during = seen["during"]  # written by the running section's ctx.save()
    assert during["complete"] is False and during["ok"] is None and during["sections"] == {}
    assert during["running"] == {"name": "fine", "figures_so_far": {"measured": 1}}
    assert during["sections_pending"] == names

    after = seen["after"]  # written when the fourth section ended
    assert after["complete"] is False and after["ok"] is None and after["sections_pending"] == ["after"]
    assert list(after["sections"]) == ["fine", "sleeps", "spins", "raises"] and after["sections"]["fine"]["value"] == 1
    for name in ("sleeps", "spins"):
        s = after["sections"][name]
        assert s["ok"] is False and s["error"] == "deadline of 0.3 s exceeded" and s["deadline_s"] == 0.3
        assert 0.3 <= s["seconds"] < 5
    assert after["sections"]["sleeps"]["figures_so_far"] == {"before_the_hang": 2}
    assert "in spins" in after["sections"]["spins"]["stopped_in"]  # where the overrun was stopped
    assert after["sections"]["raises"]["error"] == "ValueError: broken" and "traceback" in after["sections"]["raises"]

    done = report.finish({"extra": 1})
    final = json.loads(path.read_text())
    assert done["ok"] is False and final["ok"] is False and final["complete"] is True and final["extra"] == 1
    assert final["sections_pending"] == [] and final["running"] is None and list(final["sections"]) == names
    assert sections["after"]["ok"] is None


def test_a_section_over_its_deadline_is_stopped_and_the_run_goes_on(dc, synth, env, tmp_path):
    proc = _check(env, tmp_path / "out", synth, "--only", "timing_mvs", "stereo_fixture", "--deadline-scale", "2",
                  "--deadline", "timing_mvs=0.5")
    assert proc.returncode == 1, proc.stdout[-4000:] + proc.stderr[-4000:]
    report = json.loads((tmp_path / "out" / "device_check.json").read_text())
    assert report["complete"] is True and report["ok"] is False and list(report["sections"]) == ["timing_mvs",
                                                                                                "stereo_fixture"]
    cut, after = report["sections"]["timing_mvs"], report["sections"]["stereo_fixture"]
    assert cut["ok"] is False and cut["error"] == "deadline of 0.5 s exceeded" and cut["deadline_s"] == 0.5
    assert cut["seconds"] < 4  # the whole section takes longer: it was stopped, not waited for
    assert after["ok"] is True and after["deadline_s"] == 2 * dc.DEADLINES["stereo_fixture"][0]
    assert report["deadlines_s"] == {"timing_mvs": 0.5, "stereo_fixture": after["deadline_s"]}
    assert "deadline of 0.5 s exceeded" in proc.stdout


def test_bad_arguments_fail_with_one_line(dc, tmp_path, capsys):
    cases = [(["--device", "cpu", "--tiny"], "--out DIR is required"),
             (["--device", "cuda:99", "--out", str(tmp_path)], "--device cuda:99"),
             (["--device", "cpu", "--out", str(tmp_path), "--synth", str(tmp_path / "none")], "not a mocha synth"),
             (["--device", "cpu", "--out", str(tmp_path), "--shared", str(tmp_path)], "no reference/random_weights"),
             (["--device", "cpu", "--out", str(tmp_path), "--deadline", "nope=3"], "--deadline nope=3"),
             (["--device", "cpu", "--out", str(tmp_path), "--deadline", "fusion=-1"], "--deadline fusion=-1"),
             (["--device", "cpu", "--out", str(tmp_path), "--deadline-scale", "0"], "--deadline-scale 0")]
    for argv, message in cases:
        assert dc.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("device_check: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "device_check.json").exists()
