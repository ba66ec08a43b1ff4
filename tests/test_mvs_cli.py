"""Issue 7: ``mocha mvs`` end to end on the real DTU scan24 sample (quarter resolution, resized to a
multiple of 32 by MVSTestDataset) with random weights: outputs, shapes, finite values, resumability,
and the clear errors. Also the DTU *training* layout (``Rectified/``, ``Cameras/train/`` with
quarter-resolution K), built here from the same scan: ``mocha mvs`` and ``mocha fuse`` give
bit-identical depth maps and point clouds through it, and a wrong intrinsics scale is refused."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.api import save_model
from mocha_mvs.cli import main
from mocha_mvs.config import load_config
from mocha_mvs.errors import MochaInputError
from mocha_mvs.inference import mvs_output_paths, target_size
from mocha_mvs.io.cams import read_cam
from mocha_mvs.io.images import read_image
from mocha_mvs.io.pfm import read_pfm, write_pfm
from mocha_mvs.io.ply import read_ply
from mocha_mvs.io.train_scan import find_training_scan, is_training_root
from mocha_mvs.mvs import MochaMVS, MVSConfig

ROOT = Path(__file__).resolve().parents[1]
SCAN24 = ROOT.parent / "shared" / "data" / "dtu_scan24"
VIEWS = (0, 1, 9, 10)  # the fusion test's views (view 0 and its best sources)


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
        paths = mvs_output_paths(str(out), view)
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
    stamp = {v: os.stat(mvs_output_paths(str(out), v)["depth"]).st_mtime_ns for v in (23, 15)}
    os.remove(mvs_output_paths(str(out), 15)["confidence_png"])
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "1 depth maps at 128x96" in printed and "1 already done" in printed
    assert os.stat(mvs_output_paths(str(out), 23)["depth"]).st_mtime_ns == stamp[23]
    assert os.path.isfile(mvs_output_paths(str(out), 15)["confidence_png"])
    assert main(argv) == 0
    assert "0 depth maps" in capsys.readouterr().out


def test_run_mvs_takes_a_loaded_model_and_a_layout(scan, weights, tmp_path):
    from mocha_mvs.api import load_model
    from mocha_mvs.inference import run_mvs
    from mocha_mvs.io.scan import find_scan

    model, layout = load_model(weights), find_scan(scan)
    with pytest.raises(MochaInputError, match="--iters must be >= 1"):
        run_mvs(model, layout, tmp_path / "o", iters=0)
    run = run_mvs(model, layout, tmp_path / "o", ref_views=[23], image_size=(128, 96), views=3, iters=1)
    assert (run.written, run.skipped, run.size, run.iters) == ([23], [], (128, 96), 1)
    again = run_mvs(model, layout, tmp_path / "o", ref_views=[23], image_size=(128, 96), views=3)
    assert (again.written, again.skipped, again.iters) == ([], [23], model.config.iters)
    # No --iters: the summary says the number is the checkpoint's, which the CLI's help cannot quote.
    assert again.summary() == f"{tmp_path / 'o'}: 0 depth maps at 128x96 (3 views, {model.config.iters} " \
                              "iterations (the checkpoint's config.iters), cpu fp32), 1 already done"
    assert "1 iterations, cpu" in run.summary()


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
    depth = read_pfm(mvs_output_paths(str(out), 23)["depth"])
    conf = read_pfm(mvs_output_paths(str(out), 23)["confidence"])
    assert depth.shape == (96, 128) and np.isfinite(depth).all() and (depth > 0).all()
    assert np.isfinite(conf).all() and ((conf >= 0) & (conf <= 1)).all()


def _cam_text(K, E, depth_line: str) -> str:
    # repr() round-trips float64 exactly, and K / 4 * 4 is exact in binary: the training cams carry
    # exactly the test cams' intrinsics.
    rows = ["extrinsic", *(" ".join(repr(float(x)) for x in r) for r in E), "", "intrinsic",
            *(" ".join(repr(float(x)) for x in r) for r in K), "", depth_line]
    return "\n".join(rows) + "\n"


@pytest.fixture(scope="module")
def layouts(scan, tmp_path_factory):
    """(test scan folder, training root) holding the same scan 24 at light 3."""
    test = scan
    train = tmp_path_factory.mktemp("layouts") / "train_root"
    (train / "Rectified" / "scan24_train").mkdir(parents=True)
    (train / "Cameras" / "train").mkdir(parents=True)
    shutil.copy(SCAN24 / "pair.txt", train / "Cameras" / "pair.txt")
    for img in sorted((test / "images").glob("*.png")):
        v = int(img.stem)
        shutil.copy(img, train / "Rectified" / "scan24_train" / f"rect_{v + 1:03d}_3_r5000.png")
        cam = read_cam(test / "cams" / f"{v:08d}_cam.txt")
        depth_line = (test / "cams" / f"{v:08d}_cam.txt").read_text().strip().splitlines()[-1]
        K = cam.K.copy()
        K[:2] /= 4
        (train / "Cameras" / "train" / f"{v:08d}_cam.txt").write_text(_cam_text(K, cam.cam_T_world, depth_line))
    return test, train


def test_training_root_is_read_with_quarter_K_times_four(layouts):
    test, train = layouts
    assert is_training_root(train) and not is_training_root(test)
    layout = find_training_scan(train, 24)
    assert layout.cam_dir == "Cameras/train" and layout.intrinsics_scale == 4.0
    for v in (0, 23, 48):
        np.testing.assert_array_equal(layout.camera(v).K, read_cam(test / "cams" / f"{v:08d}_cam.txt").K)
    assert layout.images[23].endswith("Rectified/scan24_train/rect_024_3_r5000.png")


def test_mvs_training_layout_equals_test_layout(layouts, weights, tmp_path, capsys):
    test, train = layouts
    common = ["--weights", str(weights), "--ref-views", "23", "--image-size", "128x96", "--views", "3",
              "--iters", "1", "--threads", "2", "--no-progress"]
    assert main(["mvs", "--scan-dir", str(test), "--out", str(tmp_path / "a"), *common]) == 0
    assert main(["mvs", "--scan-dir", str(train), "--train-scan", "24", "--out", str(tmp_path / "b"), *common]) == 0
    for key in ("depth", "confidence"):
        a = read_pfm(mvs_output_paths(str(tmp_path / "a"), 23)[key])
        b = read_pfm(mvs_output_paths(str(tmp_path / "b"), 23)[key])
        assert a.shape == (96, 128) and np.isfinite(a).all()
        np.testing.assert_array_equal(a, b)


def test_fuse_training_layout_equals_test_layout(layouts, tmp_path):
    test, train = layouts
    pair = tmp_path / "pair.txt"
    pair.write_text(f"{len(VIEWS)}\n" + "".join(
        f"{r}\n{len(VIEWS) - 1} " + " ".join(f"{s} 1.0" for s in VIEWS if s != r) + "\n" for r in VIEWS))
    depth_dir = tmp_path / "depth"
    rng = np.random.default_rng(0)
    for v in VIEWS:  # a smooth fake depth near the object's distance, so that fusion keeps points
        yy, xx = np.mgrid[0:300, 0:400].astype(np.float32)
        write_pfm(depth_dir / "depth_est" / f"{v:08d}.pfm",
                  (600 + 0.05 * xx + 0.02 * yy + rng.normal(0, 0.01, (300, 400))).astype(np.float32))
    args = ["--depth-dir", str(depth_dir), "--pair", str(pair), "--mode", "normal", "--min-views", "1",
            "--pixel-thresh", "50", "--rel-thresh", "0.5", "--quiet"]
    assert main(["fuse", "--scan-dir", str(test), "--out", str(tmp_path / "a.ply"), *args]) == 0
    assert main(["fuse", "--scan-dir", str(train), "--train-scan", "24", "--out", str(tmp_path / "b.ply"), *args]) == 0
    a, b = read_ply(tmp_path / "a.ply"), read_ply(tmp_path / "b.ply")
    assert len(a.xyz) > 1000
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.rgb, b.rgb)


def test_training_layout_errors(layouts, weights, tmp_path, capsys):
    test, train = layouts
    base = ["mvs", "--weights", str(weights), "--out", str(tmp_path / "o"), "--image-size", "128x96",
            "--no-progress"]
    assert main(base + ["--scan-dir", str(train)]) == 2
    assert "pass --train-scan N" in capsys.readouterr().err
    assert main(base + ["--scan-dir", str(train), "--train-scan", "25"]) == 2
    assert "scan 25 has no image folder" in capsys.readouterr().err
    # The quarter K read at scale 1 keeps the principal point inside the image: only the centre test catches it.
    assert main(base + ["--scan-dir", str(train), "--train-scan", "24", "--intrinsics-scale", "1"]) == 2
    err = capsys.readouterr().err
    assert "00000000_cam.txt" in err and "far from the centre" in err and len(err.strip().splitlines()) == 1
    assert main(base + ["--scan-dir", str(test), "--train-scan", "24"]) == 2
    assert "test scan folder" in capsys.readouterr().err
    assert main(base + ["--scan-dir", str(train), "--train-scan", "24", "--light", "7"]) == 2
    assert not (tmp_path / "o").exists()
    # MVSNet's dtu_training keeps the 1600x1200 originals in Cameras/: refused against the 400x300 images.
    (train / "Cameras" / "train").rename(train / "Cameras" / "train_off")
    try:
        for src in sorted((SCAN24 / "cams_full").glob("*_cam.txt")):
            shutil.copy(src, train / "Cameras" / src.name)
        assert main(base + ["--scan-dir", str(train), "--train-scan", "24"]) == 2
        err = capsys.readouterr().err
        assert "Cameras/00000000_cam.txt" in err and "K is for another image size" in err
    finally:
        for f in (train / "Cameras").glob("*_cam.txt"):
            f.unlink()
        (train / "Cameras" / "train_off").rename(train / "Cameras" / "train")
