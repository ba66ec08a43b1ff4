"""Issue 7: ``mocha mvs`` end to end on the real DTU scan24 sample (quarter resolution, resized to a
multiple of 32 by MVSTestDataset) with random weights: outputs, shapes, finite values, resumability,
and the clear errors."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.api import save_model
from mocha_mvs.cli import main
from mocha_mvs.commands.mvs import output_paths, target_size
from mocha_mvs.config import load_config
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io.cams import read_cam
from mocha_mvs.io.images import read_image
from mocha_mvs.io.pfm import read_pfm
from mocha_mvs.mvs import MochaMVS, MVSConfig

ROOT = Path(__file__).resolve().parents[1]
SCAN24 = ROOT.parent / "shared" / "data" / "dtu_scan24"


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    d = tmp_path_factory.mktemp("scan24")
    shutil.copytree(SCAN24 / "quarter" / "images", d / "images")
    shutil.copytree(SCAN24 / "quarter" / "cams", d / "cams")
    shutil.copy(SCAN24 / "pair.txt", d / "pair.txt")
    return d


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "tiny_mvs.safetensors"
    save_model(path, MochaMVS(load_config(MVSConfig, ROOT / "configs" / "mvs" / "tiny_cpu.yaml")))
    return path


def test_mvs_on_real_dtu_scan24_is_resumable(scan, weights, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["mvs", "--weights", str(weights), "--scan-dir", str(scan), "--out", str(out), "--ref-views", "23", "15",
            "--image-size", "128x96", "--views", "4", "--iters", "1", "--threads", "2", "--no-progress"]
    assert main(argv) == 0
    assert "2 depth maps at 128x96" in capsys.readouterr().out
    for view in (23, 15):
        paths = output_paths(str(out), view)
        depth = read_pfm(paths["depth"])
        conf = read_pfm(paths["confidence"])
        assert depth.shape == conf.shape == (96, 128)
        assert np.isfinite(depth).all() and np.isfinite(conf).all()
        cam = read_cam(paths["cam"])
        lo, hi = cam.depth_range()
        # Hypotheses span [lo, hi]; an untrained net's estimate stays near them (index ~ 0..1).
        assert (depth > 0.5 * lo).all() and (depth < 2 * hi).all()
        assert ((conf >= 0) & (conf <= 1)).all()
        assert read_image(paths["depth_png"]).shape == (96, 128, 3)
        assert read_image(paths["confidence_png"]).shape == (96, 128, 3)
        # The written camera is at the depth map's resolution (400x300 cams scaled to 128x96).
        assert 0 < cam.K[0, 2] < 128 and 0 < cam.K[1, 2] < 96
    stamp = {v: os.stat(output_paths(str(out), v)["depth"]).st_mtime_ns for v in (23, 15)}
    os.remove(output_paths(str(out), 15)["confidence_png"])
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "1 depth maps at 128x96" in printed and "1 already done" in printed
    assert os.stat(output_paths(str(out), 23)["depth"]).st_mtime_ns == stamp[23]
    assert os.path.isfile(output_paths(str(out), 15)["confidence_png"])
    assert main(argv) == 0
    assert "0 depth maps" in capsys.readouterr().out


def test_mvs_errors(scan, weights, tmp_path, capsys):
    base = ["mvs", "--weights", str(weights), "--scan-dir", str(scan), "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(base + ["--ref-views", "23"]) == 2  # 400x300 is not a multiple of 32
    assert "multiple of 32" in capsys.readouterr().err
    assert main(base + ["--ref-views", "99", "--image-size", "128x96"]) == 2
    assert main(base + ["--views", "1"]) == 2
    assert main(base + ["--cam-dir", "cams_1", "--image-size", "128x96"]) == 2
    assert "cams_1/ not found" in capsys.readouterr().err
    assert main(["mvs", "--weights", str(tmp_path / "none.safetensors"), "--scan-dir", str(scan), "--out",
                 str(tmp_path)]) == 2
    assert not (tmp_path / "o").exists()


def test_target_size():
    assert target_size(1600, 1152, None, None, "x") is None
    assert target_size(1600, 1200, "1600x1152", None, "x") == (1600, 1152)
    assert target_size(1600, 1200, None, 800, "x") == (800, 576)
    with pytest.raises(MochaInputError, match="multiple of 32"):
        target_size(1600, 1200, None, None, "x")
    with pytest.raises(MochaInputError, match="WxH"):
        target_size(1600, 1200, "1600", None, "x")


@pytest.mark.parametrize("config", ["igev_mvs", "mocha_mvs"])
def test_full_size_configs_run_through_mocha_mvs(config, scan, tmp_path, capsys):
    """Both published-size configurations build from their YAML and run end to end (random weights)."""
    torch.manual_seed(0)
    cfg = load_config(MVSConfig, ROOT / "configs" / "mvs" / f"{config}.yaml", ["iters=1"])
    weights = tmp_path / f"{config}.safetensors"
    save_model(weights, MochaMVS(cfg))
    out = tmp_path / "out"
    assert main(["mvs", "--weights", str(weights), "--scan-dir", str(scan), "--out", str(out), "--ref-views", "23",
                 "--image-size", "128x96", "--views", "3", "--no-progress"]) == 0
    depth = read_pfm(output_paths(str(out), 23)["depth"])
    conf = read_pfm(output_paths(str(out), 23)["confidence"])
    assert depth.shape == (96, 128) and np.isfinite(depth).all() and (depth > 0).all()
    assert np.isfinite(conf).all() and ((conf >= 0) & (conf <= 1)).all()
