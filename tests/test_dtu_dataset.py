"""DTU datasets on a fake 2-scan training root (real scan-24 cameras, made-up images and depths) and the
real test-layout sample: the schema holds, items are deterministic per (seed, epoch, index), and the
IGEV-MVS augmentations do what they say."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_mvs.data.dtu import DTUTrainDataset, DTUTrainLayout, MVSTestDataset
from mocha_mvs.data.schema import validate_item
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io import ViewPairs, read_cam, write_cam, write_image, write_pair, write_pfm

DTU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dtu_scan24"
W, H = 400, 300
VIEWS = 12


@pytest.fixture(scope="module")
def train_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dtu_train")
    rng = np.random.default_rng(0)
    srcs = {v: [u for u in range(VIEWS) if u != v] for v in range(VIEWS)}
    write_pair(root / "Cameras" / "pair.txt", ViewPairs(refs=list(range(VIEWS)), sources=[srcs[v] for v in srcs]))
    for v in range(VIEWS):
        cam = read_cam(DTU / "quarter" / "cams" / f"{v:08d}_cam.txt")
        # MVSNet's training cams are for the 1/4-size depth maps: store K/2 and scale back by 2.
        K = cam.K.copy()
        K[:2] /= 2
        write_cam(root / "Cameras" / "train" / f"{v:08d}_cam.txt", type(cam)(**{**cam.__dict__, "K": K}))
    for scan in (3, 5):
        for v in range(VIEWS):
            for light in range(2):
                img = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
                write_image(root / "Rectified" / f"scan{scan}_train" / f"rect_{v + 1:03d}_{light}_r5000.png", img)
            depth = rng.uniform(500, 800, size=(H, W)).astype(np.float32)
            depth[:10] = 0
            write_pfm(root / "Depths" / f"scan{scan}_train" / f"depth_map_{v:04d}.pfm", depth)
            write_image(root / "Depths" / f"scan{scan}_train" / f"depth_visual_{v:04d}.png",
                        np.where(depth > 0, 255, 0).astype(np.uint8))
    return root


LAYOUT = DTUTrainLayout(intrinsics_scale=2.0)


def test_train_items_follow_schema_and_are_deterministic(train_root):
    ds = DTUTrainDataset(train_root, scans=[3, 5], lights=[0, 1], seed=7, layout=LAYOUT)
    assert len(ds) == 2 * 2 * VIEWS
    a, b = ds[5], ds[5]
    for key in ("images", "intrinsics", "cam_T_world", "depth", "mask", "view_ids", "depth_min"):
        assert torch.equal(a[key], b[key]), key
    assert a["images"].shape == (5, 3, H, W)
    assert a["view_ids"][0] == a["meta"]["ref"] and len(set(a["view_ids"].tolist())) == 5
    assert not a["mask"][0, :10].any() and a["mask"][0, 10:].all()
    ds.set_epoch(1)
    c = ds[5]
    assert not torch.equal(a["images"], c["images"])  # a new epoch draws new augmentations


def test_scene_scale_scales_translation_depth_and_range_together(train_root):
    plain = DTUTrainDataset(train_root, scans=[3], lights=[0], robust=False, layout=LAYOUT)[0]
    aug = DTUTrainDataset(train_root, scans=[3], lights=[0], robust=True, seed=1, layout=LAYOUT)[0]
    s = float(aug["depth_max"] / plain["depth_max"])
    assert 0.8 <= s <= 1.25 and abs(s - 1) > 1e-6
    assert torch.allclose(aug["depth"], plain["depth"] * s, rtol=1e-6)
    assert float(aug["depth_min"] / plain["depth_min"]) == pytest.approx(s, rel=1e-6)
    ref_t = aug["cam_T_world"][0, :3, 3]
    assert torch.allclose(ref_t, plain["cam_T_world"][0, :3, 3] * s, rtol=1e-5)


def test_validation_items_use_the_first_sources_without_jitter(train_root):
    ds = DTUTrainDataset(train_root, scans=[3], lights=[1], robust=False, layout=LAYOUT)
    item = ds[2]
    assert item["view_ids"].tolist() == [2, 0, 1, 3, 4]
    from mocha_mvs.io import read_image

    raw = read_image(train_root / "Rectified" / "scan3_train" / "rect_003_1_r5000.png")
    assert torch.allclose(item["images"][0], torch.from_numpy(raw).permute(2, 0, 1).float() / 255)
    K = item["intrinsics"][0].double().numpy()
    np.testing.assert_allclose(K, read_cam(DTU / "quarter" / "cams" / "00000002_cam.txt").K, rtol=1e-6)


def test_missing_scan_fails_before_any_step(train_root):
    with pytest.raises(MochaInputError, match=r"scan 9 is in the scan list but .*rect_001_0_r5000.png does not"):
        DTUTrainDataset(train_root, scans=[3, 9], layout=LAYOUT)


def test_test_layout_dataset_on_real_scan(tmp_path):
    scan = tmp_path / "scan24"
    shutil.copytree(DTU / "quarter" / "images", scan / "images")
    shutil.copytree(DTU / "quarter" / "cams", scan / "cams")
    shutil.copy(DTU / "pair.txt", scan / "pair.txt")
    ds = MVSTestDataset([scan], num_views=5, image_size=(320, 224), ref_views=[0, 7])
    assert len(ds) == 2
    item = ds[0]
    assert item["images"].shape == (5, 3, 224, 320)
    assert item["view_ids"].tolist()[:1] == [0]
    K0 = read_cam(scan / "cams" / "00000000_cam.txt").K
    assert float(item["intrinsics"][0, 0, 2]) == pytest.approx(K0[0, 2] * 0.8 + 0.5 * (0.8 - 1), rel=1e-6)
    lo, hi = float(item["depth_min"]), float(item["depth_max"])
    assert 400 < lo < hi < 1000


def test_schema_rejects_k_at_the_wrong_resolution():
    item = {
        "images": torch.zeros(2, 3, 30, 40),
        "intrinsics": torch.tensor([[[100.0, 0, 80], [0, 100, 60], [0, 0, 1]]] * 2),
        "cam_T_world": torch.eye(4).expand(2, 4, 4), "depth_min": torch.tensor(1.0), "depth_max": torch.tensor(2.0),
        "view_ids": torch.tensor([0, 1]),
    }
    with pytest.raises(MochaInputError, match="principal point lies outside the 40x30 image"):
        validate_item(item, "toy")
