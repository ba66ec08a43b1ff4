"""Issue 18: ``bench/device_check.py --device cpu --tiny``, the CPU twin of the GPU device check, so that
it cannot rot: every section passes with its figures in the JSON report, with open3d and trimesh
unimportable (the GPU machine has neither), and bad arguments fail with one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mocha_mvs.testing.fixtures import STEREO_TOLERANCES

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "device_check.py"


@pytest.fixture(scope="module")
def dc(script):
    return script


@pytest.fixture(scope="module")
def run(dc, tmp_path_factory):
    """One tiny CPU run: (report, stdout)."""
    tmp = tmp_path_factory.mktemp("device_check")
    dc.make_synth(tmp / "synth")  # rendered here: the check itself must not need open3d
    blocked = tmp / "blocked"
    blocked.mkdir()
    for name in ("open3d", "trimesh"):
        (blocked / f"{name}.py").write_text("raise ImportError('not installed on the GPU machine')\n")
    path = [str(blocked), str(REPO)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--tiny", "--out", str(tmp / "out"),
                           "--synth", str(tmp / "synth")], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=1200)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return json.loads((tmp / "out" / "device_check.json").read_text()), proc.stdout


def test_every_section_passes_and_is_timed(dc, run):
    report, stdout = run
    assert report["format"] == dc.FORMAT and report["ok"] is True and report["tiny"] is True
    assert list(report["sections"]) == list(dc.SECTIONS)
    for name, section in report["sections"].items():
        assert section["ok"] is True, (name, section.get("error"), section.get("traceback"))
        assert section["seconds"] > 0 and section["cpu_seconds"] > 0 and "error" not in section, name
        assert name in stdout  # each section prints its wall time as it ends
    assert report["machine"]["torch"] == torch.__version__ and report["machine"]["device"] == "cpu"
    assert report["machine"]["peak_rss_gib"] > 0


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


def test_timings_have_every_precision(run):
    sections = run[0]["sections"]
    mvs, stereo = sections["timing_mvs"], sections["timing_stereo"]
    assert (mvs["size"], mvs["views"], mvs["iters"]) == ("64x32", 3, 2)
    assert list(mvs["configs"]) == ["tiny_cpu"] and list(stereo["iters"]) == ["1", "2"]
    for timings in [*mvs["configs"].values(), *stereo["iters"].values()]:
        assert list(timings) == ["fp32", "bf16"]  # no TF32 on the CPU
        for t in timings.values():
            assert t["finite"] is True and t["median_s"] > 0 and len(t["runs_s"]) == 1
            assert t["peak_allocated_gib"].startswith("n/a")


def test_resumed_mixed_precision_training_repeats_the_uninterrupted_run(run):
    for head in ("mvs", "stereo"):
        r = run[0]["sections"][f"train_resume_{head}"]
        assert r["precision"] == "bfloat16" and r["judged_steps"] == [2, 3]
        assert list(r["losses_uninterrupted"]) == ["1", "2", "3"] and list(r["losses_resumed"]) == ["2", "3"]
        assert max(r["relative_loss_diff"].values()) <= 1e-5 and r["lr_equal"] is True
        assert r["losses_uninterrupted"]["1"] != r["losses_uninterrupted"]["3"]  # the steps changed the weights


def test_bad_arguments_fail_with_one_line(dc, tmp_path, capsys):
    cases = [(["--device", "cpu", "--tiny"], "--out DIR is required"),
             (["--device", "cuda:99", "--out", str(tmp_path)], "--device cuda:99"),
             (["--device", "cpu", "--out", str(tmp_path), "--synth", str(tmp_path / "none")], "not a mocha synth"),
             (["--device", "cpu", "--out", str(tmp_path), "--shared", str(tmp_path)], "no reference/random_weights")]
    for argv, message in cases:
        assert dc.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("device_check: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "device_check.json").exists()
