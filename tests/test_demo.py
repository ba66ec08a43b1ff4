"""Issue 9: ``mocha demo`` end to end, the bundled models found by name, and the demo's helpers."""

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.cli import main
from mocha_mvs.io.cams import CamFile

ROOT = Path(__file__).resolve().parents[1]

# What the committed mvs-tiny-synth reaches on the held-out test scan below (docs/TRAINING.md), with a
# margin: a regression guard on CI's smaller setup (6 views x 4), not the claim, which the slow test holds.
DEMO_OVERALL_CEILING_MM = 2.5  # measured 2.123 mm at 6 views x 4, 640x512 (2026-12-17, the committed weights)
# docs/TRAINING.md's targets ("What the bundled models reach"), on the setup they are claimed for: the default
# `mocha demo` (seed 9001, 640x512, 10 views, 5 per depth map). The targets themselves, not the measured
# figures: measured 1.662 mm overall and 0.88 mm / 88.5 % (2026-12-17), so each holds with a margin.
TARGET_OVERALL_MM = 2.0
TARGET_DEPTH_MEDIAN_MM = 2.0
TARGET_PCT_4MM = 70.0
TARGET_WALL_S = 300.0  # measured 51 s quiet, 231 s at load 4-5 (docs/BENCHMARKS.md)
# bad-2 (%) of the committed stereo weights on Motorcycle, plus a margin: measured 21.9 % (2026-12-17;
# StereoSGBM 9.3 %, the model of 2026-12-13 77.2 %).
STEREO_DEMO_BAD2_CEILING = 24.0


# ---- bundled models ------------------------------------------------------------------------------

@pytest.mark.parametrize("name, head", [("mvs-tiny-synth", "mocha_mvs"), ("stereo-tiny-synth", "mocha_stereo")])
def test_bundled_models_load_by_name_and_are_small(name, head):
    from mocha_mvs import zoo
    from mocha_mvs.api import load_model

    path = zoo.weights_path(name)
    assert path.parent == ROOT / "mocha_mvs" / "weights"
    assert path.stat().st_size <= 15 * 2**20
    model = load_model(name)
    assert model.config.head == head
    assert not model.training
    n_params = sum(p.numel() for p in model.parameters())
    assert 0.3e6 < n_params < 3.5e6, n_params


def test_unknown_model_name_is_a_one_line_user_error(capsys, tmp_path):
    from mocha_mvs import zoo
    from mocha_mvs.errors import MochaInputError

    with pytest.raises(MochaInputError, match="unknown bundled model 'nope'"):
        zoo.weights_path("nope")
    assert zoo.resolve(str(tmp_path / "x.safetensors")) == str(tmp_path / "x.safetensors")
    rc = main(["demo", "--out", str(tmp_path / "o"), "--weights", str(tmp_path / "missing.safetensors")])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing.safetensors" in err


def test_bundled_weights_ship_as_package_data():
    text = (ROOT / "pyproject.toml").read_text()
    assert '"weights/*.safetensors"' in text
    assert "[tool.setuptools.package-data]" in text


def test_training_configs_hold_out_the_demo_seed():
    import yaml

    from mocha_mvs.demo import DEMO_SEED

    for cfg in ("mvs_tiny_synth.yaml", "stereo_tiny_synth.yaml"):
        text = (ROOT / "configs" / "zoo" / cfg).read_text()
        data = yaml.safe_load(text)
        assert not set(data["data"]["train_scans"]) & set(data["data"]["val_scans"])
    script = (ROOT / "tools" / "train_zoo.sh").read_text()
    seeds = [int(s) for s in __import__("re").findall(r"mocha synth \S+ .*--seed (\d+)", script)]
    assert len(seeds) == 2 and DEMO_SEED not in seeds


# ---- helpers -------------------------------------------------------------------------------------

def test_fill_holes_takes_the_smaller_neighbour_and_keeps_values():
    from mocha_mvs.demo import fill_holes

    nan = np.nan
    d = np.array([[nan, 5.0, nan, nan, 9.0, nan],
                  [nan, nan, nan, nan, nan, nan],
                  [3.0, nan, 7.0, 8.0, nan, 2.0]])
    f = fill_holes(d)
    np.testing.assert_array_equal(f[0], [5.0, 5.0, 5.0, 5.0, 9.0, 9.0])
    np.testing.assert_array_equal(f[1], np.zeros(6))
    np.testing.assert_array_equal(f[2], [3.0, 3.0, 7.0, 8.0, 2.0, 2.0])


def test_mask_share_counts_points_inside_every_seeing_view():
    from mocha_mvs.demo import mask_share

    K = np.array([[50.0, 0, 20.0], [0, 50.0, 15.0], [0, 0, 1]])
    cam_a = CamFile(K=K, cam_T_world=np.eye(4))
    T = np.eye(4)
    T[0, 3] = -2.0  # camera b sits at x = +2
    cam_b = CamFile(K=K, cam_T_world=T)
    mask = np.zeros((30, 40), bool)
    mask[10:20, 15:25] = True  # a box around the principal point
    pts = np.array([[0.0, 0.0, 10.0],    # a: (20, 15) in; b: (10, 15) out
                    [2.0, 0.0, 10.0],    # a: (30, 15) out; b: (20, 15) in
                    [0.2, 0.0, 10.0],    # a: (21, 15) in; b: (11, 15) out
                    [0.0, 0.0, -5.0],    # behind both cameras: seen by none
                    [0.04, 0.0, 100.0]])  # far: a (20.02, 15) in, b (19.02, 15) in
    share = mask_share(pts, [cam_a, cam_b], [mask, mask])
    assert share["points_seen"] == 4
    assert share["points_inside_all"] == pytest.approx(25.0)
    assert share["projections_inside"] == pytest.approx(100 * 5 / 8)


def test_depth_errors_pool_valid_pixels_only():
    from mocha_mvs.demo import depth_errors

    gt = np.array([[500.0, 600.0], [0.0, 700.0]])
    pred = np.array([[501.0, 605.0], [550.0, 0.0]])
    e = depth_errors([pred], [gt])
    assert e["abs_err_mm"] == pytest.approx(3.0)
    assert e["median_err_mm"] == pytest.approx(3.0)
    assert e["pct_2mm"] == pytest.approx(50.0)
    assert e["coverage"] == pytest.approx(100 * 2 / 3)


def test_summary_figure_tiles_panels_in_a_grid():
    from mocha_mvs.viz import summary_figure

    panels = [(f"p{i}", np.full((8, 10, 3), 40 * i, np.uint8)) for i in range(5)]
    fig = summary_figure(panels, columns=3, scale=2, footer="one\ntwo")
    assert fig.dtype == np.uint8 and fig.ndim == 3
    tile_h, tile_w = 22 + 16, 20
    assert fig.shape[1] == 3 * tile_w + 2 * 6
    assert fig.shape[0] == 2 * (tile_h + 6) + 18 * 2 + 6
    assert (fig[22 + 2, 2] == 0).all() and (fig[22 + 2, tile_w + 6 + 2] == 40).all()


# ---- the demo itself -----------------------------------------------------------------------------

def test_demo_refuses_a_foreign_non_empty_folder(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["demo", "--out", str(tmp_path)]) == 2
    assert "not a previous mocha demo output" in capsys.readouterr().err
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_mocha_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--views", "6", "--src-views", "4", "--threads", "2"]) == 0
    printed = capsys.readouterr().out
    print(printed)
    assert "DTU evaluation (mm): acc" in printed and "time (s): synth" in printed
    doc = json.loads((out / "demo.json").read_text())
    assert doc["status"] == "done"
    for key in ("acc", "comp", "overall"):
        assert np.isfinite(doc[key]) and doc[key] > 0
    assert doc["overall"] == pytest.approx((doc["acc"] + doc["comp"]) / 2)
    assert doc["overall"] <= DEMO_OVERALL_CEILING_MM
    # The depth target holds on this smaller setup too (measured 0.93 mm, so the margin is 2x).
    assert doc["depth"]["median_err_mm"] <= TARGET_DEPTH_MEDIAN_MM
    assert set(doc["seconds"]) >= {"synth", "mvs", "fuse", "eval", "figure", "total"}
    for v in range(6):
        assert (out / "mvs" / "depth_png" / f"{v:08d}.png").is_file()
        assert (out / "mvs" / "confidence_png" / f"{v:08d}.png").is_file()
    for key in ("fused", "error_ply", "comp_ply", "summary"):
        assert os.path.getsize(doc["files"][key]) > 0
    from mocha_mvs.io.images import read_image
    from mocha_mvs.io.ply import read_ply

    assert len(read_ply(doc["files"]["fused"]).xyz) == doc["n_points"] > 0
    assert read_image(doc["files"]["summary"]).shape[1] >= 3 * 640  # three 640x512 tiles a row, not upscaled


@pytest.mark.slow
def test_mocha_demo_meets_the_documented_targets_on_the_documented_setup(tmp_path, capsys):
    """docs/TRAINING.md's demo rows, as claimed: the default demo, every target asserted (about a minute
    on 2 quiet cores, so not in CI; docs/TRAINING.md says when it last ran and what it gave)."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--threads", "2"]) == 0
    print(capsys.readouterr().out)
    doc = json.loads((out / "demo.json").read_text())
    assert doc["seed"] == 9001 and doc["weights"] == "mvs-tiny-synth"
    assert len(os.listdir(out / "mvs" / "depth_est")) == 10
    depth = doc["depth"]
    print(f"overall {doc['overall']:.3f} mm, depth median {depth['median_err_mm']:.3f} mm, "
          f"{depth['pct_4mm']:.1f} % < 4 mm, {doc['seconds']['total']:.1f} s")
    assert doc["overall"] <= TARGET_OVERALL_MM
    assert depth["median_err_mm"] <= TARGET_DEPTH_MEDIAN_MM
    assert depth["pct_4mm"] >= TARGET_PCT_4MM
    assert doc["seconds"]["total"] <= TARGET_WALL_S


def test_a_previous_demo_folder_is_cleared_for_a_rerun(tmp_path):
    from mocha_mvs.demo import _prepare_out

    (tmp_path / "mvs" / "depth_est").mkdir(parents=True)
    (tmp_path / "mvs" / "depth_est" / "00000000.pfm").write_bytes(b"old")
    (tmp_path / "demo.json").write_text("{}")
    _prepare_out(tmp_path, ["data", "mvs", "eval"])
    assert not (tmp_path / "mvs").exists() and (tmp_path / "demo.json").exists()


def test_mocha_demo_stereo(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--stereo", "--out", str(out), "--threads", "2"]) == 0
    printed = capsys.readouterr().out
    print(printed)
    assert "stereo-tiny-synth" in printed and "StereoSGBM" in printed and "bad-2" in printed
    for name in ("disp_mocha.png", "disp_sgbm.png", "disp_gt.png", "summary.png", "disp_mocha.pfm"):
        assert (out / "stereo" / name).stat().st_size > 0
    from mocha_mvs.io.pfm import read_pfm

    assert read_pfm(out / "stereo" / "disp_mocha.pfm").shape == (500, 741)
    bad2 = float(re.search(r"stereo-tiny-synth\s+EPE\s+[\d.]+ px\s+bad-2\s+([\d.]+) %", printed).group(1))
    assert bad2 <= STEREO_DEMO_BAD2_CEILING, bad2
