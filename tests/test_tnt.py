"""Issue 17, Tanks and Temples: ``mocha synth --layout tnt`` writes the MVSNet-preprocessed layout with exact GT,
and ``mocha tnt`` (``tools/run_tnt.sh``) runs it: per-view depth ranges from the cam files, images resized to
a multiple of 32 with K scaled, fusion with the per-scene settings of ``configs/datasets/tnt.yaml``, and the
leaderboard's ``{Scene}.ply`` and ``{Scene}.log`` (one entry per image, as the toolbox reads it, also when
a cam file is missing); finished scenes are skipped.

The replica is tiny (192x108 frames, 5-6 views) and the model the bundled ``mvs-tiny-synth``, so each test
takes seconds; the settings of the real run are the config's, as they are (only the image size, the views
per depth map and the confidence threshold of the uncalibrated tiny model are replaced).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mocha_core.geometry import scale_intrinsics
from mocha_mvs import zoo
from mocha_mvs.cli import main
from mocha_mvs.data.synthetic import layout_tnt
from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.cams import DepthLine, read_cam
from mocha_mvs.io.pfm import read_pfm
from mocha_mvs.io.ply import read_ply
from mocha_mvs.io.trajectory import LogEntry, read_trajectory_log, write_trajectory_log
from mocha_mvs.testsets.config import load_dataset_config
from mocha_mvs.testsets.tnt import run_tnt, tnt_paths

REPO = Path(__file__).resolve().parents[1]
SIZE = (192, 108)  # 16:9, as the real 1920x1080 frames
RUN_SIZE = (192, 96)  # the config's 1920x1024 at this scale: resized, not cropped
FAST = dict(weights="mvs-tiny-synth", image_size=RUN_SIZE, views=3, conf_thresh=0.0)
# Family: intermediate, short-range cams, 5 consistent sources needed (so 6 views); Auditorium: advanced, cams/.
SCENES = {"Family": ("intermediate", 1, 6), "Auditorium": ("advanced", 9, 5)}


@pytest.fixture(scope="module")
def replica(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tnt_root")
    for _, scan, views in SCENES.values():
        layout_tnt.write_tnt_scene(root, scan, size=SIZE, num_views=views, seed=3, workers=1)
    return root


@pytest.fixture(scope="module")
def ran(replica, tmp_path_factory):
    out = tmp_path_factory.mktemp("tnt_out")
    return out, run_tnt(replica, out, scenes=list(SCENES), say=lambda msg: None, **FAST)


def _cams(folder: Path) -> dict[int, object]:
    return {int(p.name[:8]): read_cam(p) for p in sorted(folder.glob("*_cam.txt"))}


def test_the_replica_has_the_tnt_layout_with_per_view_ranges_around_the_exact_gt(replica):
    for name, (split, _, views) in SCENES.items():
        scene = replica / split / name
        assert sorted(p.name for p in (scene / "images").iterdir()) == [f"{v:08d}.jpg" for v in range(views)]
        assert (scene / "pair.txt").is_file() and (scene / "ground_truth" / f"{name}.ply").is_file()
        long = _cams(scene / "cams")
        short = _cams(layout_tnt.short_range_cam_dir(replica, name)) if split == "intermediate" else long
        assert sorted(long) == sorted(short) == list(range(views))
        for v, cam in long.items():
            assert cam.depth_line == DepthLine.MIN_INTERVAL_NUM_MAX
            assert cam.depth_min + cam.depth_interval * (cam.depth_num - 1) == pytest.approx(cam.depth_max)
            gt = read_pfm(layout_tnt.gt_depth_path(replica, split, name, v))
            assert gt.shape == (SIZE[1], SIZE[0]) and gt.max() < 2.0  # metres, not mm
            lo, hi = short[v].depth_range()
            assert lo < gt[gt > 0].min() and gt.max() < hi  # every GT depth inside the view's own range
            assert cam.depth_min <= lo and hi <= cam.depth_max  # cams/ are the wider ones
            np.testing.assert_allclose(cam.cam_T_world, short[v].cam_T_world, atol=1e-9)


def test_mocha_synth_layout_tnt_names_scans_after_the_real_scenes(tmp_path, capsys):
    assert main(["synth", str(tmp_path), "--layout", "tnt", "--scans", "2", "--size", "32x20", "--views", "2",
                 "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "intermediate/Family" in out and "intermediate/Francis" in out
    assert (tmp_path / "intermediate" / "Francis" / "cams" / "00000001_cam.txt").is_file()
    assert (tmp_path / "intermediate" / "short_range_cameras" / "cams_francis").is_dir()
    # DTU-only options are refused with another layout rather than ignored.
    assert main(["synth", str(tmp_path / "x"), "--layout", "tnt", "--stereo"]) == 2
    assert "--stereo applies to --layout dtu only" in capsys.readouterr().err


def test_run_tnt_writes_the_cloud_and_the_log_of_the_cam_files(replica, ran):
    out, res = ran
    assert [s.scene for s in res.scenes] == list(SCENES) and not res.skipped
    for name, (split, _, views) in SCENES.items():
        paths = tnt_paths(out, split, name)
        entries = read_trajectory_log(paths["log"])
        cams = _cams(replica / split / name / "cams")
        assert [e.metadata for e in entries] == [(v, v, 0) for v in range(views)]
        for e in entries:  # camera-to-world: the inverse of the cam file's extrinsic
            np.testing.assert_allclose(e.world_T_cam, np.linalg.inv(cams[e.metadata[0]].cam_T_world), atol=1e-9)
            np.testing.assert_allclose(e.world_T_cam @ cams[e.metadata[0]].cam_T_world, np.eye(4), atol=1e-9)
        cloud = read_ply(paths["ply"])
        assert len(cloud) > 100 and cloud.rgb is not None
        gt = read_ply(replica / split / name / "ground_truth" / f"{name}.ply").xyz
        dist, _ = cKDTree(gt).query(cloud.xyz)
        # Metres: the scene is ~0.7 m away, its GT points ~8 mm apart. Measured 2026-12-21: medians 4.0 mm
        # (Family) and 3.8 mm (Auditorium), as docs/DATASETS.md says; the bound is twice that, for other CPUs'
        # rounding and the fusion thresholds' borderline pixels.
        assert np.median(dist) < 0.008
        # The depth maps: at the resized size, with each view's own range from the cam file the split uses.
        cam_dir = layout_tnt.short_range_cam_dir(replica, name) if split == "intermediate" else \
            replica / split / name / "cams"
        for v, src in _cams(cam_dir).items():
            used = read_cam(Path(paths["depths"]) / "cams" / f"{v:08d}_cam.txt")
            assert used.depth_range() == pytest.approx(src.depth_range(), rel=1e-6)  # float32 on the way
            sx, sy = RUN_SIZE[0] / SIZE[0], RUN_SIZE[1] / SIZE[1]
            np.testing.assert_allclose(used.K, scale_intrinsics(src.K, sx, sy), atol=1e-4)  # pixel-centre rule
            assert read_pfm(Path(paths["depths"]) / "depth_est" / f"{v:08d}.pfm").shape == (RUN_SIZE[1], RUN_SIZE[0])


def test_a_rerun_skips_finished_scenes_also_through_tools_run_tnt(replica, ran, tool_env):
    out, first = ran
    plys = {s.scene: os.path.getmtime(s.outputs[0]) for s in first.scenes}
    again = run_tnt(replica, out, scenes=list(SCENES), say=lambda msg: None, **FAST)
    assert again.skipped == list(SCENES)
    proc = subprocess.run(["bash", str(REPO / "tools" / "run_tnt.sh"), str(replica), str(out), "--weights",
                           "mvs-tiny-synth", "--splits", "intermediate", "advanced", "--scenes", *SCENES, "--device",
                           "cpu", "--image-size", "192x96", "--views", "3", "--conf-thresh", "0"],
                          capture_output=True, text=True, env=tool_env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "0 scenes run, 2 skipped" in proc.stdout and "configs/datasets/tnt.yaml" in proc.stdout
    assert {s.scene: os.path.getmtime(s.outputs[0]) for s in first.scenes} == plys


def test_the_step_by_step_commands_of_docs_datasets_give_the_same_cloud(replica, ran, tmp_path):
    out, _ = ran
    scene = replica / "advanced" / "Auditorium"  # min_views 3 in configs/datasets/tnt.yaml
    assert main(["mvs", "--weights", "mvs-tiny-synth", "--scan-dir", str(scene), "--out", str(tmp_path / "d"),
                 "--views", "3", "--image-size", "192x96", "--device", "cpu", "--no-progress"]) == 0
    assert main(["fuse", "--scan-dir", str(scene), "--depth-dir", str(tmp_path / "d"), "--out",
                 str(tmp_path / "Auditorium.ply"), "--mode", "normal", "--min-views", "3", "--pixel-thresh", "1",
                 "--rel-thresh", "0.01", "--conf-thresh", "0", "--device", "cpu", "--quiet"]) == 0
    mine = read_ply(tmp_path / "Auditorium.ply").xyz
    theirs = read_ply(tnt_paths(out, "advanced", "Auditorium")["ply"]).xyz
    assert np.array_equal(mine[np.lexsort(mine.T)], theirs[np.lexsort(theirs.T)])


def test_a_scene_absent_from_the_config_is_one_line_naming_the_config(replica, tmp_path, capsys):
    config = str(REPO / "configs" / "datasets" / "tnt.yaml")
    with pytest.raises(MochaInputError, match=r"tnt\.yaml: scene 'Barn' is not in this config"):
        run_tnt(replica, tmp_path, weights="mvs-tiny-synth", scenes=["Barn"], say=lambda msg: None)
    rc = main(["tnt", str(replica), str(tmp_path / "o"), "--weights", "mvs-tiny-synth", "--scenes", "Barn",
               "--config", config])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and config in err[0] and "'Barn'" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o").exists()


def test_a_two_value_depth_line_is_refused_naming_the_cam_file(replica, tmp_path, capsys):
    root = tmp_path / "root"
    shutil.copytree(replica / "advanced" / "Auditorium", root / "advanced" / "Auditorium")
    cam = root / "advanced" / "Auditorium" / "cams" / "00000002_cam.txt"
    lines = cam.read_text().splitlines()
    lo, interval, _, _ = lines[-1].split()
    cam.write_text("\n".join([*lines[:-1], f"{lo} {interval}"]) + "\n")  # MVSNet's DTU-style line
    with pytest.raises(MochaFormatError, match="00000002_cam.txt.*4-value depth line"):
        run_tnt(root, tmp_path / "out", scenes=["Auditorium"], say=lambda msg: None, **FAST)
    assert not (tmp_path / "out").exists()  # refused before anything ran
    # The same through the command line: exit 2, one line naming the file.
    capsys.readouterr()
    rc = main(["tnt", str(root), str(tmp_path / "out"), "--weights", "mvs-tiny-synth", "--scenes", "Auditorium",
               "--image-size", "192x96", "--views", "3", "--conf-thresh", "0", "--device", "cpu", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and str(cam) in err[0] and "4-value depth line" in err[0], err
    assert not (tmp_path / "out").exists()


def _config_with_views(tmp_path: Path, scene: str, views: int) -> Path:
    """configs/datasets/tnt.yaml with ``views: N`` on one scene (the per-scene setting the real config allows)."""
    text = (REPO / "configs" / "datasets" / "tnt.yaml").read_text()
    line = next(ln for ln in text.splitlines() if f"name: {scene}," in ln)
    path = tmp_path / "tnt.yaml"
    path.write_text(text.replace(line, line.replace("}", f", views: {views}}}")))
    return path


def test_a_scenes_own_views_setting_is_used_and_a_rerun_with_other_settings_is_refused(replica, tmp_path, capsys):
    config = _config_with_views(tmp_path, "Auditorium", 4)
    out = tmp_path / "out"
    fast = {k: v for k, v in FAST.items() if k != "views"}  # the views come from the config
    said = []
    res = run_tnt(replica, out, config=config, scenes=["Auditorium"], say=said.append, **fast)
    assert res.scenes[0].views == 4 and any("(4 per depth map)" in line for line in said)
    paths = tnt_paths(out, "advanced", "Auditorium")
    record = json.loads(Path(paths["depths"] + ".settings.json").read_text())
    assert record["depth_maps"]["views"] == 4 and record["depth_maps"]["image_size"] == list(RUN_SIZE)
    assert record["fusion"]["min_views"] == 3 and record["fusion"]["conf_thresh"] == 0.0
    mtimes = {p: os.path.getmtime(p) for p in (paths["ply"], paths["log"])}

    # Other views, image size, weights or (the scene being finished) fusion thresholds: refused, one line
    # through the command line, before anything is written.
    for extra, why in ((["--views", "3"], "--views 4, this run 3"),
                       (["--image-size", "160x96"], "--image-size 192x96, this run 160x96"),
                       (["--conf-thresh", "0.5"], "fusion conf_thresh 0.0, this run 0.5")):
        args = {"--views": None, "--image-size": "192x96", "--conf-thresh": "0"}
        args.update(dict(zip(extra[::2], extra[1::2])))
        argv = [a for k, v in args.items() if v is not None for a in (k, v)]
        rc = main(["tnt", str(replica), str(out), "--weights", "mvs-tiny-synth", "--config", str(config), "--scenes",
                   "Auditorium", "--device", "cpu", "--no-progress", *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1, err
        assert paths["depths"] in err[0] and why in err[0] and "--overwrite" in err[0], err[0]
    with pytest.raises(MochaInputError, match="--weights"):
        run_tnt(replica, out, config=config, scenes=["Auditorium"], say=lambda msg: None,
                **{**fast, "weights": "stereo-tiny-synth"})
    assert {p: os.path.getmtime(p) for p in mtimes} == mtimes
    # The same checkpoint under another path is the same model: skipped.
    shutil.copy(zoo.resolve("mvs-tiny-synth"), tmp_path / "copy.safetensors")
    again = run_tnt(replica, out, config=config, scenes=["Auditorium"], say=lambda msg: None,
                    **{**fast, "weights": tmp_path / "copy.safetensors"})
    assert again.skipped == ["Auditorium"]

    # An unfinished scene fuses with this run's thresholds (its depth maps kept); other views need --overwrite.
    depth0 = Path(paths["depths"]) / "depth_est" / "00000000.pfm"
    depth_mtime = os.path.getmtime(depth0)
    os.remove(paths["ply"])
    run_tnt(replica, out, config=config, scenes=["Auditorium"], say=lambda msg: None, **{**fast, "conf_thresh": 0.1})
    assert os.path.getmtime(depth0) == depth_mtime
    assert json.loads(Path(paths["depths"] + ".settings.json").read_text())["fusion"]["conf_thresh"] == 0.1
    redone = run_tnt(replica, out, config=config, scenes=["Auditorium"], say=lambda msg: None, overwrite=True, **FAST)
    assert redone.scenes[0].views == 3 and not redone.skipped and os.path.getmtime(depth0) != depth_mtime
    assert json.loads(Path(paths["depths"] + ".settings.json").read_text())["depth_maps"]["views"] == 3


def test_missing_short_range_cams_are_named_with_where_they_come_from(replica, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(replica / "intermediate" / "Family", root / "intermediate" / "Family")
    with pytest.raises(MochaInputError, match=r"cams_family: camera folder not found \(MVSNet's short_range"):
        run_tnt(root, tmp_path / "out", scenes=["Family"], say=lambda msg: None, **FAST)


def test_the_config_lists_the_real_scenes_with_their_published_settings():
    cfg, path = load_dataset_config(None, "tnt")
    assert path.endswith(os.path.join("configs", "datasets", "tnt.yaml"))
    assert [(s.split, s.name) for s in cfg.scenes] == list(layout_tnt.TNT_SCENES)
    assert cfg.image_size == (1920, 1024) and cfg.views == 7 and "IterMVS" in cfg.source
    assert {s.name: s.min_views for s in cfg.scenes}["Francis"] == 6 and cfg.fusion.mode == "normal"


def _toolbox_read_log(path: Path) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """The T&T toolbox's reading of a log, written here from its format and independent of
    mocha_mvs.io.trajectory: entries in file order, each a line of three integers and four rows of a
    4x4 matrix. The toolbox pairs entry k with image k by position; the metadata is not consulted."""
    lines = path.read_text().splitlines()
    assert len(lines) % 5 == 0, "five lines per entry, no blank lines"
    entries = []
    for k in range(0, len(lines), 5):
        meta = tuple(int(t) for t in lines[k].split())
        matrix = np.array([[float(t) for t in lines[k + 1 + r].split()] for r in range(4)])
        assert len(meta) == 3 and matrix.shape == (4, 4)
        entries.append((meta, matrix))
    return entries


def _gapped_scene(replica: Path, tmp_path: Path, drop: int, *, image_too: bool) -> Path:
    """A copy of the Auditorium replica whose view ``drop`` has no cam file (and, with ``image_too``, no
    image), taken out of pair.txt so that the scan itself stays valid."""
    from mocha_mvs.io.pairs import ViewPairs, read_pair, write_pair

    root = tmp_path / "root"
    scene = Path(shutil.copytree(replica / "advanced" / "Auditorium", root / "advanced" / "Auditorium"))
    (scene / "cams" / f"{drop:08d}_cam.txt").unlink()
    if image_too:
        (scene / "images" / f"{drop:08d}.jpg").unlink()
    pairs = read_pair(scene / "pair.txt")
    kept = [(r, src, sc) for r, src, sc in zip(pairs.refs, pairs.sources, pairs.scores, strict=True) if r != drop]
    write_pair(scene / "pair.txt", ViewPairs(refs=[r for r, _, _ in kept],
                                             sources=[[v for v in src if v != drop] for _, src, _ in kept],
                                             scores=[[x for v, x in zip(src, sc, strict=True) if v != drop]
                                                     for _, src, sc in kept]))
    return root


def test_a_view_without_a_cam_gets_the_toolboxs_no_pose_entry_in_the_log(replica, tmp_path):
    drop, views = 2, SCENES["Auditorium"][2]
    root = _gapped_scene(replica, tmp_path, drop, image_too=False)
    lines: list[str] = []
    run_tnt(root, tmp_path / "out", scenes=["Auditorium"], say=lines.append, **FAST)
    entries = _toolbox_read_log(Path(tnt_paths(tmp_path / "out", "advanced", "Auditorium")["log"]))
    cams = _cams(root / "advanced" / "Auditorium" / "cams")
    # One entry per image, at the image's position: the toolbox's converters write "k k 0" and the pose,
    # or "k -1 0" and the identity for an image without one.
    assert len(entries) == views and drop not in cams
    for k, (meta, matrix) in enumerate(entries):
        if k == drop:
            assert meta == (k, -1, 0) and np.array_equal(matrix, np.eye(4))
        else:
            assert meta == (k, k, 0)
            np.testing.assert_allclose(matrix @ cams[k].cam_T_world, np.eye(4), atol=1e-9)
    assert any(f"{drop:08d}.jpg" in m and "-1 0" in m for m in lines if m.startswith("warning:"))


def test_images_numbered_with_a_gap_are_refused_before_any_depth_map(replica, tmp_path, capsys):
    root = _gapped_scene(replica, tmp_path, 1, image_too=True)
    with pytest.raises(MochaInputError, match=r"images: no image 00000001; the \.log needs an entry for every image"):
        run_tnt(root, tmp_path / "out", scenes=["Auditorium"], say=lambda msg: None, **FAST)
    assert not (tmp_path / "out" / "work" / "advanced" / "Auditorium" / "depth_est").exists()


def test_trajectory_log_round_trip_and_errors(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.1, -2.5, 3.25]
    write_trajectory_log(tmp_path / "a.log", [LogEntry(metadata=(0, 0, 0), world_T_cam=T)])
    (back,) = read_trajectory_log(tmp_path / "a.log")
    assert back.metadata == (0, 0, 0) and np.array_equal(back.world_T_cam, T)
    (tmp_path / "b.log").write_text("0 0\n" + "1 0 0 0\n" * 4)
    with pytest.raises(MochaFormatError, match=r"b\.log, line 1: expected 3 integers"):
        read_trajectory_log(tmp_path / "b.log")
    (tmp_path / "c.log").write_text("0 0 0\n" + "1 0 0 0\n" * 3)
    with pytest.raises(MochaFormatError, match="5 lines per camera"):
        read_trajectory_log(tmp_path / "c.log")

