"""Issue 17, BlendedMVS: the reader on a `mocha synth --layout blendedmvs` replica, an instant fine-tuning
run from the bundled model on it, and the bad inputs that must fail in one line naming the file.

* the replica has the official layout (the first release's lists, CRLF; 24-hex PIDs, 4-value depth lines, masked images
  beside the blended ones) and GT whose depths and translations share one unit; the current release's
  list names are found too;
* items follow the schema, take each reference's depth range from its cam file (first and last number),
  mask the pixels outside it (ends included), rescale each scan to DEPTH_MIN = 100 and draw views exactly
  as the DTU reader does;
* `mocha train --config configs/instant/blendedmvs.yaml` fine-tunes end to end;
* a missing list file, a depth map of the wrong size, a 2-value depth line: exit 2, one line, the file named.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.cli import main as mocha
from mocha_mvs.data.blendedmvs import BlendedMVSDataset, BlendedMVSLayout, find_scan_list, read_scan_list
from mocha_mvs.data.synthetic import layout_blendedmvs as BL
from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io import read_cam, read_pfm, write_pfm
from mocha_mvs.io.cams import DepthLine
from mocha_mvs.io.images import read_image

REPO = Path(__file__).resolve().parents[1]
INSTANT = str(REPO / "configs" / "instant" / "blendedmvs.yaml")
W, H, VIEWS = 64, 32, 6
LAYOUT = BlendedMVSLayout(image_size=(W, H))


@pytest.fixture(scope="module")
def replica(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bmvs")
    assert mocha(["synth", str(root), "--layout", "blendedmvs", "--scans", "2", "--size", f"{W}x{H}",
                  "--views", str(VIEWS), "--workers", "2"]) == 0
    return root


@pytest.fixture()
def copy(replica, tmp_path) -> Path:
    """A private copy of the replica, for the tests that break a file."""
    return Path(shutil.copytree(replica, tmp_path / "bmvs"))


def _lists(root: Path) -> tuple[list[str], list[str]]:
    return read_scan_list(root / "training_list.txt"), read_scan_list(root / "validation_list.txt")


def test_replica_has_the_official_layout(replica):
    train, val = _lists(replica)
    assert len(train) == 1 and len(val) == 1 and train != val
    assert (replica / "all_list.txt").read_bytes() == f"{train[0]}\r\n{val[0]}\r\n".encode()
    for pid in train + val:
        assert re.fullmatch(r"[0-9a-f]{24}", pid)
        for v in range(VIEWS):
            for path in (BL.image_path(replica, pid, v), BL.masked_image_path(replica, pid, v)):
                assert read_image(path).shape == (H, W, 3)
            cam = read_cam(BL.cam_path(replica, pid, v), expect_depth_line=DepthLine.MIN_INTERVAL_NUM_MAX)
            assert cam.depth_min + cam.depth_interval * cam.depth_num == pytest.approx(cam.depth_max, rel=1e-6)
            depth = read_pfm(BL.depth_path(replica, pid, v))
            assert depth.shape == (H, W)
            inside = (depth >= cam.depth_min) & (depth <= cam.depth_max)
            # The 0.5 / 99.5 percentile range leaves a few surface pixels outside, for the validity rule.
            assert 0.95 < inside[depth > 0].mean() < 1.0
        assert (BL.pair_path(replica, pid)).is_file()


def test_replica_depths_and_translations_share_one_unit(replica):
    # Reproject view 0's GT into its best source: a depth map in other units than the poses would miss by
    # the unit factor (0.01..10), the exact GT by the nearest-pixel lookup only.
    pid = _lists(replica)[0][0]
    cams = [read_cam(BL.cam_path(replica, pid, v)) for v in range(2)]
    d0, d1 = (read_pfm(BL.depth_path(replica, pid, v)).astype(np.float64) for v in range(2))
    ys, xs = np.nonzero(d0 > 0)
    pix = np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)
    X0 = np.linalg.inv(cams[0].K) @ pix * d0[ys, xs]
    src_T_ref = cams[1].cam_T_world @ np.linalg.inv(cams[0].cam_T_world)
    X1 = src_T_ref[:3, :3] @ X0 + src_T_ref[:3, 3:]
    uv = cams[1].K @ X1
    u, v = np.rint(uv[0] / uv[2]).astype(int), np.rint(uv[1] / uv[2]).astype(int)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    rel = np.abs(d1[v[ok], u[ok]] - X1[2, ok]) / X1[2, ok]
    assert ok.mean() > 0.5 and np.median(rel) < 0.01


def test_items_follow_the_schema_with_per_view_ranges_and_the_validity_rule(replica):
    train, _ = _lists(replica)
    pid = train[0]
    ds = BlendedMVSDataset(root=replica, scans=train, num_views=3, robust=False, layout=LAYOUT)
    assert len(ds) == VIEWS and ds.skipped == []
    first = read_cam(BL.cam_path(replica, pid, 0))
    assert ds.scan_scale[pid] == pytest.approx(100.0 / first.depth_min)
    lows = set()
    for index in range(len(ds)):
        item = ds[index]
        ref = item["meta"]["ref"]
        assert item["images"].shape == (3, 3, H, W) and item["depth"].shape == (1, H, W)
        assert item["view_ids"].tolist()[0] == ref
        cam = read_cam(BL.cam_path(replica, pid, ref))
        s = ds.scan_scale[pid]
        assert float(item["depth_min"]) == pytest.approx(cam.depth_min * s, rel=1e-6)
        assert float(item["depth_max"]) == pytest.approx(cam.depth_max * s, rel=1e-6)
        lows.add(round(float(item["depth_min"]), 3))
        raw = read_pfm(BL.depth_path(replica, pid, ref))
        rule = (raw > 0) & (raw >= cam.depth_min) & (raw <= cam.depth_max)
        assert torch.equal(item["mask"][0], torch.from_numpy(rule))
        assert (raw[~rule] > 0).any(), "the replica leaves pixels outside the range"
        assert torch.all(item["depth"][0][~item["mask"][0]] == 0)
        np.testing.assert_allclose(item["depth"][0].numpy()[rule], raw[rule] * s, rtol=1e-6)
        # The blended image is read, never the _masked one beside it.
        img = read_image(BL.image_path(replica, pid, ref)).astype(np.float32) / 255.0
        np.testing.assert_allclose(item["images"][0].numpy().transpose(1, 2, 0), img, atol=1e-6)
        T = read_cam(BL.cam_path(replica, pid, ref)).cam_T_world
        np.testing.assert_allclose(item["cam_T_world"][0, :3, 3].numpy(), T[:3, 3] * s, rtol=1e-5)
    assert len(lows) == VIEWS, "every view has its own depth range"


def test_two_readers_give_identical_items_drawn_by_the_dtu_rule(replica):
    train, _ = _lists(replica)
    a = BlendedMVSDataset(root=replica, scans=train, num_views=3, seed=5, layout=LAYOUT, crop=(32, 32))
    b = BlendedMVSDataset(root=replica, scans=train, num_views=3, seed=5, layout=LAYOUT, crop=(32, 32))
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for index in (0, 3):
            x, y = a[index], b[index]
            assert x["meta"] == y["meta"]
            for key in ("images", "intrinsics", "cam_T_world", "depth_min", "depth_max", "view_ids", "depth", "mask"):
                assert torch.equal(x[key], y[key]), (epoch, index, key)
            # The DTU reader's draws: generator (seed, epoch, index), sources without replacement from the
            # first 10 of pair.txt, then the scale.
            _, ref, srcs = a.metas[index]
            rng = np.random.default_rng([5, epoch, index])
            pool = srcs[:10]
            views = [ref] + [pool[i] for i in rng.choice(len(pool), size=2, replace=False)]
            scale = rng.uniform(0.8, 1.25)
            assert x["view_ids"].tolist() == views
            assert float(x["depth_min"]) == pytest.approx(
                read_cam(BL.cam_path(replica, train[0], ref)).depth_min * a.scan_scale[train[0]] * scale, rel=1e-6)
            assert x["images"].shape == (3, 3, 32, 32)
    a.set_epoch(0)
    first = a[0]["images"]
    a.set_epoch(1)
    assert not torch.equal(first, a[0]["images"]), "another epoch, other draws"


def test_list_files_crlf_blank_lines_and_configurable_paths(replica, tmp_path, monkeypatch):
    train, val = _lists(replica)
    own = tmp_path / "lists" / "mine.txt"
    own.parent.mkdir()
    own.write_bytes(f"\r\n{val[0]}\r\n\r\n{train[0]}\r\n".encode())
    assert read_scan_list(own) == [val[0], train[0]]
    assert find_scan_list(replica, str(own)) == str(own)  # absolute
    monkeypatch.chdir(tmp_path)
    assert find_scan_list(replica, "lists/mine.txt") == "lists/mine.txt"  # not under the root: from the cwd
    assert find_scan_list(replica, "training_list.txt") == str(replica / "training_list.txt")
    twice = tmp_path / "twice.txt"
    twice.write_text(f"{train[0]}\n{train[0]}\n")
    with pytest.raises(MochaFormatError, match="twice.txt, line 2: PID .* is listed twice"):
        read_scan_list(twice)


def test_validity_takes_both_ends_of_the_cam_line_inclusive_and_not_min_plus_interval_times_num(copy):
    """The rule of IGEV-MVS's and IterMVS's current readers: DEPTH_MIN <= d <= DEPTH_MAX, the first and
    last numbers of the line. The line below has MIN + INTERVAL x NUM = 2.6, not 6: the far end is 6."""
    train, _ = _lists(copy)
    pid, ref = train[0], 0
    cam_file = BL.cam_path(copy, pid, ref)
    lines = cam_file.read_text().splitlines()
    lines[-1] = "2.5 0.01 10 6.0"  # 2.5 and 6.0 are exact in float32, so the file's float32 map can hit them
    cam_file.write_text("\n".join(lines) + "\n")
    f32 = np.float32
    row = np.array([np.nextafter(f32(2.5), f32(0)), 2.5, 4.0, 6.0, np.nextafter(f32(6.0), f32(7)), 0.0, np.nan,
                    np.inf, -4.0], dtype=np.float32)
    want = np.array([False, True, True, True, False, False, False, False, False])
    depth = np.full((H, W), 4.0, dtype=np.float32)
    depth[0, :len(row)] = row
    write_pfm(BL.depth_path(copy, pid, ref), depth)
    ds = BlendedMVSDataset(root=copy, scans=[pid], num_views=3, robust=False,
                           layout=BlendedMVSLayout(image_size=(W, H), scale_to=0.0))
    index = next(i for i, (_, r, _) in enumerate(ds.metas) if r == ref)
    item = ds[index]
    assert (float(item["depth_min"]), float(item["depth_max"])) == (2.5, 6.0)
    mask = item["mask"][0].numpy()
    np.testing.assert_array_equal(mask[0, :len(row)], want)
    assert mask[1:].all() and mask[0, len(row):].all()
    np.testing.assert_array_equal(item["depth"][0].numpy()[0, :len(row)], np.where(want, row, 0))


def test_the_current_release_list_names_are_found_and_named_in_the_error(copy, tmp_path, capsys):
    train, val = _lists(copy)
    # The current YoYo000/BlendedMVS lists: the training list renamed (LF line ends), the validation
    # list in project_lists/ (still CRLF).
    (copy / "training_list.txt").unlink()
    (copy / "BlendedMVS_training.txt").write_text("".join(f"{p}\n" for p in train))
    (copy / "project_lists").mkdir()
    (copy / "validation_list.txt").rename(copy / "project_lists" / "validation_list.txt")
    found = find_scan_list(copy, "training_list.txt", "training list")
    assert found == str(copy / "BlendedMVS_training.txt") and read_scan_list(found) == train
    found = find_scan_list(copy, "validation_list.txt", "validation list")
    assert found == str(copy / "project_lists" / "validation_list.txt") and read_scan_list(found) == val
    (copy / "BlendedMVS_training.txt").unlink()
    with pytest.raises(MochaInputError) as err:
        find_scan_list(copy, "training_list.txt", "training list")
    assert str(err.value) == (f"{copy / 'training_list.txt'}: training list not found (nor "
                              f"{copy / 'BlendedMVS_training.txt'}, {copy / 'project_lists/BlendedMVS_training.txt'})")
    assert "BlendedMVS_training.txt" in _train_fails(capsys, copy, tmp_path / "run")
    # A list named in the config is looked for under that name only.
    with pytest.raises(MochaInputError, match=r"mine\.txt: training list not found$"):
        find_scan_list(copy, "mine.txt", "training list")


def test_a_view_without_a_usable_depth_range_is_left_out(copy):
    train, _ = _lists(copy)
    pid = train[0]
    cam_file = BL.cam_path(copy, pid, 2)
    lines = cam_file.read_text().splitlines()
    lines[-1] = "0 0 192 0"  # the official README's "depth_min and depth_max ... smaller or equal to zero"
    cam_file.write_text("\n".join(lines) + "\n")
    ds = BlendedMVSDataset(root=copy, scans=train, num_views=3, layout=LAYOUT)
    assert [(p, v) for p, v, _ in ds.skipped] == [(pid, 2)] and str(cam_file) in ds.skipped[0][2]
    assert len(ds) == VIEWS - 1
    assert all(ref != 2 and 2 not in srcs for _, ref, srcs in ds.metas)


def _train_fails(capsys, root: Path, out: Path, *extra: str) -> str:
    rc = mocha(["train", "--config", INSTANT, f"data.root={root}", f"out_dir={out}", "progress=false", *extra])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists(), "a refused run writes nothing"
    return err


def test_missing_list_file_is_one_line_naming_it(copy, tmp_path, capsys):
    (copy / "validation_list.txt").unlink()
    with pytest.raises(MochaInputError, match="validation_list.txt: validation list"):
        find_scan_list(copy, "validation_list.txt", "validation list")
    err = _train_fails(capsys, copy, tmp_path / "run")
    assert str(copy / "validation_list.txt") in err
    err = _train_fails(capsys, copy, tmp_path / "run", "data.blendedmvs.train_list=nowhere.txt")
    assert str(copy / "nowhere.txt") in err


def test_errors_about_the_lists_and_the_layout_settings_name_the_list_or_config_file(copy, tmp_path, capsys):
    train, val = _lists(copy)
    shutil.rmtree(copy / val[0])  # the validation list names a PID whose folder is gone
    err = _train_fails(capsys, copy, tmp_path / "run")
    assert f"{copy / 'validation_list.txt'}: PID {val[0]} is listed but {copy / val[0]} does not exist" in err
    # PIDs given in the config instead of a list file: the config is named.
    err = _train_fails(capsys, copy, tmp_path / "run", f"data.val_scans=['{val[0]}']")
    assert f"data.val_scans of {INSTANT}: PID {val[0]} is listed" in err
    # A layout setting of the wrong shape: the config's data.blendedmvs is named.
    err = _train_fails(capsys, copy, tmp_path / "run", "data.blendedmvs.image_size=[64, 32, 1]")
    assert f"data.blendedmvs of {INSTANT}: image_size [64, 32, 1]: expected [W, H] or []" in err
    with pytest.raises(MochaInputError, match=r"^lists/mine\.txt \(for .*\): the scan list is empty$"):
        BlendedMVSDataset(root=copy, scans=[], layout=LAYOUT, scans_from="lists/mine.txt")


def test_depth_map_of_the_wrong_size_is_one_line_naming_it(copy, tmp_path, capsys):
    train, _ = _lists(copy)
    bad = BL.depth_path(copy, train[0], 3)
    write_pfm(bad, np.ones((H // 2, W // 2), dtype=np.float32))
    with pytest.raises(MochaFormatError, match=rf"{re.escape(str(bad))}: the depth map is 32x16, the images are 64x32"):
        BlendedMVSDataset(root=copy, scans=train, layout=LAYOUT)
    assert str(bad) in _train_fails(capsys, copy, tmp_path / "run")
    # Read at item time as well (check_files=False skips the header pass).
    ds = BlendedMVSDataset(root=copy, scans=train, num_views=3, robust=False, layout=LAYOUT, check_files=False)
    index = next(i for i, (_, ref, _) in enumerate(ds.metas) if ref == 3)
    with pytest.raises(MochaFormatError, match="the depth map is 32x16"):
        ds[index]


def test_two_value_depth_line_is_one_line_naming_the_cam_file(copy, tmp_path, capsys):
    train, _ = _lists(copy)
    cam_file = BL.cam_path(copy, train[0], 1)
    lines = cam_file.read_text().splitlines()
    lo, _, _, hi = lines[-1].split()
    lines[-1] = f"{lo} {hi}"  # PatchmatchNet's "DEPTH_MIN DEPTH_MAX", not BlendedMVS's four numbers
    cam_file.write_text("\n".join(lines) + "\n")
    with pytest.raises(MochaFormatError, match="expected a depth line of variant min_interval_num_max"):
        BlendedMVSDataset(root=copy, scans=train, layout=LAYOUT)
    assert str(cam_file) in _train_fails(capsys, copy, tmp_path / "run")


def test_instant_fine_tuning_runs_end_to_end(replica, tmp_path):
    from mocha_mvs.api import load_model
    from mocha_mvs.engine.trainer import train
    from mocha_mvs.zoo import weights_path

    out = tmp_path / "run"
    # Two steps of batch 1 and one validation item keep it to seconds; the recipe's path is the same.
    start = f"init_checkpoint={weights_path('mvs-tiny-synth')}"
    result = train(INSTANT, [f"data.root={replica}", f"out_dir={out}", start, "steps=2", "batch_size=1",
                             "val_every=2", "val_at_start=false", "data.val_max_items=1", "ckpt_every=2",
                             "progress=false", "tensorboard=false", "optim.extra_steps=2"])
    assert result["step"] == 2 and result["best"]["metric"] == "abs_err_mm"
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert sum('"loss"' in ln for ln in lines) == 2 and sum('"val"' in ln for ln in lines) == 1
    model = load_model(out / "checkpoints" / "best" / "model.safetensors", expect_head="mocha_mvs")
    assert model.config.num_depths == 48


def test_recipe_loads_through_the_typed_loader():
    from mocha_mvs.config import load_config
    from mocha_mvs.engine.config import TrainConfig

    cfg = load_config(TrainConfig, REPO / "configs" / "mvs" / "blendedmvs.yaml")
    assert cfg.data.kind == "blendedmvs" and cfg.init_checkpoint.endswith("model.safetensors")
    assert cfg.data.blendedmvs.image_size == (768, 576) and cfg.data.crop == () and cfg.data.num_views == 5
    assert cfg.freeze_bn == "bn2d" and cfg.optim.lr == pytest.approx(2e-4)


def test_synth_refuses_dtu_only_options_for_blendedmvs(tmp_path, capsys):
    assert mocha(["synth", str(tmp_path / "x"), "--layout", "blendedmvs", "--stereo", "--size", "32x32"]) == 2
    err = capsys.readouterr().err
    assert "--stereo applies to --layout dtu only, not blendedmvs" in err and not (tmp_path / "x").exists()
