"""Issue 17, ETH3D high-res: ``mocha synth --layout eth3d`` writes the undistorted DSLR layout (a COLMAP text model
in metres) with exact GT, and ``mocha eth3d`` (``tools/run_eth3d.sh``) runs it: ``mocha colmap-import`` with the
longest side capped, depth maps, fusion with the per-scene settings of ``configs/datasets/eth3d.yaml``, and the
evaluation's ``{scene}.ply`` (the model's frame and metres) and ``{scene}.txt`` (runtime); finished scenes are
skipped.

Tiny sizes (240x160 images capped to 192x128, 5 views) and the bundled ``mvs-tiny-synth``: seconds per test.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mocha_core.geometry import scale_intrinsics
from mocha_mvs.cli import main
from mocha_mvs.custom.colmap_import import resized_size
from mocha_mvs.data.synthetic import layout_eth3d
from mocha_mvs.data.synthetic.replica import square_pixel_K
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io.cams import read_cam
from mocha_mvs.io.colmap import read_colmap_model
from mocha_mvs.io.pfm import read_pfm
from mocha_mvs.io.ply import read_ply
from mocha_mvs.testsets.config import load_dataset_config
from mocha_mvs.testsets.eth3d import eth3d_paths, run_eth3d

REPO = Path(__file__).resolve().parents[1]
SIZE = (240, 160)  # 3:2, as the real 6048x4032 images
MAX_SIZE = 192  # -> 192x128, as the config's 1920 gives 1920x1280
VIEWS = 5
SCENE, SPLIT = "courtyard", "training"  # replica scan 1; 1 consistent source needed (IterMVS)
FAST = dict(weights="mvs-tiny-synth", max_size=MAX_SIZE, views=3, conf_thresh=0.0)


@pytest.fixture(scope="module")
def replica(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eth3d_root")
    layout_eth3d.write_eth3d_scene(root, 1, size=SIZE, num_views=VIEWS, seed=5, workers=1)
    return root


@pytest.fixture(scope="module")
def ran(replica, tmp_path_factory):
    out = tmp_path_factory.mktemp("eth3d_out")
    return out, run_eth3d(replica, out, scenes=[SCENE], say=lambda msg: None, **FAST)


def test_the_replica_is_a_colmap_model_in_metres_with_exact_observations(replica):
    model = read_colmap_model(replica / SCENE / "dslr_calibration_undistorted")
    assert model.paths["images"].endswith("images.txt")  # text, as ETH3D ships it
    (cam,) = model.cameras.values()
    assert cam.model == "PINHOLE" and (cam.width, cam.height) == SIZE
    np.testing.assert_allclose(cam.pinhole_K(), square_pixel_K(SIZE), atol=1e-9)
    assert [im.name for im in model.images.values()] == [layout_eth3d.image_name(k) for k in range(VIEWS)]
    for k, im in enumerate(model.images.values()):
        assert (replica / SCENE / "images" / im.name).is_file()
        gt = read_pfm(layout_eth3d.gt_depth_path(replica, SCENE, k))
        assert gt.shape == (SIZE[1], SIZE[0]) and 0.3 < gt[gt > 0].min() and gt.max() < 2.0  # metres
        # Every observation is its point's projection (COLMAP pixels: corner origin, so +0.5).
        seen = im.point3d_ids >= 0
        xyz = model.points.xyz[np.searchsorted(model.points.ids, im.point3d_ids[seen])]
        cam_pts = xyz @ im.cam_T_world[:3, :3].T + im.cam_T_world[:3, 3]
        uv = cam_pts[:, :2] / cam_pts[:, 2:] @ cam.pinhole_K()[:2, :2].T + cam.pinhole_K()[:2, 2]
        np.testing.assert_allclose(uv + 0.5, im.xys[seen], atol=1e-6)
    assert len(model.points) > 100 and np.all(np.diff(model.points.track_offsets) >= 2)
    assert (replica / SCENE / "dslr_scan_eval" / "scan_alignment.mlp").is_file()


def test_mocha_synth_layout_eth3d_names_scans_after_the_real_scenes(tmp_path, capsys):
    assert main(["synth", str(tmp_path), "--layout", "eth3d", "--scans", "2", "--size", "48x32", "--views", "2",
                 "--workers", "1"]) == 0
    assert "delivery_area (training)" in capsys.readouterr().out
    assert (tmp_path / "delivery_area" / "dslr_calibration_undistorted" / "points3D.txt").is_file()


def test_run_eth3d_imports_runs_and_fuses_in_the_models_metres(replica, ran):
    out, res = ran
    (scene,) = res.scenes
    assert scene.scene == SCENE and not scene.skipped and scene.points > 100
    paths = eth3d_paths(out, SPLIT, SCENE)
    # The import capped the longest side: 240x160 -> 192x128, K by the pixel-centre rule.
    scan_cam = read_cam(Path(paths["scan"]) / "cams" / "00000000_cam.txt")
    s = MAX_SIZE / SIZE[0]
    np.testing.assert_allclose(scan_cam.K, scale_intrinsics(square_pixel_K(SIZE), s, s), atol=1e-6)
    assert read_pfm(Path(paths["depths"]) / "depth_est" / "00000000.pfm").shape == (128, 192)
    cloud = read_ply(paths["ply"])
    gt = read_ply(replica / SCENE / "dslr_scan_eval" / "scan1.ply").xyz
    dist, _ = cKDTree(gt).query(cloud.xyz)
    # Metres: in the COLMAP model's frame and unit, as the evaluation compares. Measured 2026-12-21: median
    # 6.6 mm (docs/DATASETS.md); the bound is 1.5x that, for other CPUs' rounding and borderline pixels.
    assert np.median(dist) < 0.010
    runtime = Path(paths["txt"]).read_text()
    assert runtime.startswith("runtime ") and runtime.endswith("\n")
    stages = json.loads(Path(paths["times"]).read_text())
    assert set(stages) == {"import", "mvs", "fuse"}
    assert float(runtime.split()[1]) == pytest.approx(sum(stages.values()), abs=1e-3)


def test_a_rerun_skips_finished_scenes_also_through_tools_run_eth3d(replica, ran, tool_env):
    out, first = ran
    ply = first.scenes[0].outputs[0]
    mtime = os.path.getmtime(ply)
    assert run_eth3d(replica, out, scenes=[SCENE], say=lambda msg: None, **FAST).skipped == [SCENE]
    proc = subprocess.run(["bash", str(REPO / "tools" / "run_eth3d.sh"), str(replica), str(out), "--weights",
                           "mvs-tiny-synth", "--scenes", SCENE, "--device", "cpu", "--max-size", str(MAX_SIZE),
                           "--views", "3", "--conf-thresh", "0"],
                          capture_output=True, text=True, env=tool_env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "0 scenes run, 1 skipped" in proc.stdout and "configs/datasets/eth3d.yaml" in proc.stdout
    assert os.path.getmtime(ply) == mtime


def test_a_rerun_with_other_settings_is_refused_unless_overwrite(replica, ran, tmp_path, capsys):
    out, _ = ran
    paths = eth3d_paths(out, SPLIT, SCENE)
    record = json.loads(Path(paths["work"] + ".settings.json").read_text())
    assert record["depth_maps"]["max_size"] == MAX_SIZE and record["depth_maps"]["views"] == 3
    mtime = os.path.getmtime(paths["ply"])
    rc = main(["eth3d", str(replica), str(out), "--weights", "mvs-tiny-synth", "--scenes", SCENE, "--device", "cpu",
               "--max-size", "160", "--views", "3", "--conf-thresh", "0", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert paths["work"] in err[0] and "--max-size 192, this run 160" in err[0] and "--overwrite" in err[0]
    assert os.path.getmtime(paths["ply"]) == mtime
    # --overwrite redoes it from scratch: a new scan at the new size, the runtime of this run only.
    work = tmp_path / "out"
    shutil.copytree(out, work)
    before = json.loads(Path(eth3d_paths(work, SPLIT, SCENE)["times"]).read_text())
    res = run_eth3d(replica, work, scenes=[SCENE], say=lambda msg: None, overwrite=True, **{**FAST, "max_size": 160})
    assert not res.skipped
    new = eth3d_paths(work, SPLIT, SCENE)
    assert read_pfm(Path(new["depths"]) / "depth_est" / "00000000.pfm").shape == (96, 160)
    assert json.loads(Path(new["work"] + ".settings.json").read_text())["depth_maps"]["max_size"] == 160
    assert json.loads(Path(new["times"]).read_text())["import"] != before["import"]


def _doc_replica_commands() -> list[list[str]]:
    """The ETH3D replica block of docs/DATASETS.md, one argument list per command."""
    text = (REPO / "docs" / "DATASETS.md").read_text()
    section = text.split("### Replica (`mocha synth --layout eth3d`)", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, flags=re.S).group(1)
    return [shlex.split(line, comments=True) for line in block.replace("\\\n", " ").splitlines() if line.strip()]


def test_the_replica_commands_of_docs_datasets_run_as_written(tmp_path, tool_env):
    synth, run = _doc_replica_commands()
    assert synth[:2] == ["mocha", "synth"] and run[0] == "tools/run_eth3d.sh"
    env = {**tool_env, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "mocha_mvs", *synth[1:], "--size", "96x64", "--workers", "1"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run(["bash", str(REPO / run[0]), *run[1:], "--device", "cpu", "--no-progress"], cwd=tmp_path,
                          env=tool_env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / run[2]
    for scene in ("courtyard", "delivery_area"):
        assert (out / "training" / f"{scene}.ply").is_file() and (out / "training" / f"{scene}.txt").is_file()
    assert "2 scenes run, 0 skipped" in proc.stdout


def test_an_interrupted_scene_reuses_its_scan_and_adds_up_its_runtime(replica, ran, tmp_path):
    out, _ = ran
    work = tmp_path / "out"
    shutil.copytree(out, work)
    paths = eth3d_paths(work, SPLIT, SCENE)
    os.remove(paths["txt"])  # as if stopped after the fusion
    before = json.loads(Path(paths["times"]).read_text())
    scan_mtime = os.path.getmtime(Path(paths["scan"]) / "pair.txt")
    res = run_eth3d(replica, work, scenes=[SCENE], say=lambda msg: None, **FAST)
    assert not res.scenes[0].skipped and os.path.getmtime(Path(paths["scan"]) / "pair.txt") == scan_mtime
    after = json.loads(Path(paths["times"]).read_text())
    assert after["import"] == before["import"] and after["fuse"] > before["fuse"]


def test_the_step_by_step_commands_of_docs_datasets_give_the_same_cloud(replica, ran, tmp_path):
    out, _ = ran
    scene = replica / SCENE
    assert main(["colmap-import", str(scene / "dslr_calibration_undistorted"), str(scene / "images"),
                 str(tmp_path / "scan"), "--max-size", str(MAX_SIZE), "--quiet"]) == 0
    assert main(["mvs", "--weights", "mvs-tiny-synth", "--scan-dir", str(tmp_path / "scan"), "--out",
                 str(tmp_path / "mvs"), "--views", "3", "--max-size", str(MAX_SIZE), "--device", "cpu",
                 "--no-progress"]) == 0
    assert main(["fuse", "--scan-dir", str(tmp_path / "scan"), "--depth-dir", str(tmp_path / "mvs"), "--out",
                 str(tmp_path / f"{SCENE}.ply"), "--mode", "normal", "--min-views", "1", "--pixel-thresh", "1",
                 "--rel-thresh", "0.01", "--conf-thresh", "0", "--device", "cpu", "--quiet"]) == 0
    mine = read_ply(tmp_path / f"{SCENE}.ply").xyz
    theirs = read_ply(eth3d_paths(out, SPLIT, SCENE)["ply"]).xyz
    assert np.array_equal(mine[np.lexsort(mine.T)], theirs[np.lexsort(theirs.T)])


def test_a_scene_absent_from_the_config_is_one_line_naming_the_config(replica, tmp_path, capsys):
    config = str(REPO / "configs" / "datasets" / "eth3d.yaml")
    rc = main(["eth3d", str(replica), str(tmp_path / "o"), "--weights", "mvs-tiny-synth", "--scenes",
               "south_building", "--config", config])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and config in err[0] and "'south_building'" in err[0]
    assert not (tmp_path / "o").exists()


def test_a_scene_without_its_calibration_is_named(replica, tmp_path):
    shutil.copytree(replica / SCENE / "images", tmp_path / SCENE / "images")
    with pytest.raises(MochaInputError, match="dslr_calibration_undistorted: folder not found"):
        run_eth3d(tmp_path, tmp_path / "out", scenes=[SCENE], say=lambda msg: None, **FAST)


def test_the_config_lists_the_real_scenes_with_their_published_settings():
    cfg, _ = load_dataset_config(None, "eth3d")
    assert [(s.split, s.name) for s in cfg.scenes] == list(layout_eth3d.ETH3D_SCENES)
    assert cfg.max_size == 1920 and cfg.views == 7 and "IterMVS" in cfg.source
    # 6048x4032 capped at 1920 is exactly 1920x1280 (IGEV-MVS's ETH3D size), a multiple of 32.
    assert resized_size(6048, 4032, cfg.max_size) == (1920, 1280)
