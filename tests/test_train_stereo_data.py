"""Issue 8: stereo readers with their official validity masks (tiny fake folders in tmp_path and the
real Middlebury v2 pairs of ../shared) and the §6.3 augmentations."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mocha_mvs.data.stereo_datasets import AugmentConfig, StereoAugmentor, StereoDataset, read_kitti_disparity
from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io import write_image, write_pfm

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MB2 = SHARED / "data" / "middlebury_v2_4pairs"
H, W = 24, 40


def _img(rng) -> np.ndarray:
    return rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)


def test_kitti_2015_and_2012_readers_use_value_over_256_and_zero_as_invalid(tmp_path):
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 60000, size=(H, W)).astype(np.uint16)
    raw[:3] = 0
    for kind, (l_dir, r_dir, d_dir) in {"kitti2015": ("image_2", "image_3", "disp_occ_0"),
                                        "kitti2012": ("colored_0", "colored_1", "disp_occ")}.items():
        root = tmp_path / kind
        for name in ("000000_10.png", "000001_10.png"):
            write_image(root / "training" / l_dir / name, _img(rng))
            write_image(root / "training" / r_dir / name, _img(rng))
            (root / "training" / d_dir).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "training" / d_dir / name), raw)
        write_image(root / "training" / l_dir / "000000_11.png", _img(rng))  # the _11 frames have no GT
        ds = StereoDataset(kind, root)
        assert len(ds) == 2
        item = ds[1]
        assert item["left"].shape == (3, H, W) and item["left"].dtype == torch.float32
        assert float(item["left"].max()) > 1.0  # [0, 255], as MoCha-Stereo takes
        np.testing.assert_allclose(item["disp"][0].numpy(), raw / 256.0, rtol=1e-6)
        assert torch.equal(item["valid"][0], torch.from_numpy(raw > 0))
        assert len(StereoDataset(kind, root, scenes=[1])) == 1  # frames held out for validation
    cv2.imwrite(str(tmp_path / "8bit.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(MochaFormatError, match="16-bit PNG"):
        read_kitti_disparity(tmp_path / "8bit.png")


def test_middlebury_eval3_uses_the_nonoccluded_mask_and_inf(tmp_path):
    rng = np.random.default_rng(1)
    scene = tmp_path / "trainingQ" / "Adirondack"
    write_image(scene / "im0.png", _img(rng))
    write_image(scene / "im1.png", _img(rng))
    disp = rng.uniform(1, 60, size=(H, W)).astype(np.float32)
    disp[0, :5] = np.inf  # MiddEval3 marks unknown disparities with inf
    write_pfm(scene / "disp0GT.pfm", disp)
    nocc = np.full((H, W), 255, np.uint8)
    nocc[5:8] = 128  # occluded
    write_image(scene / "mask0nocc.png", nocc)
    item = StereoDataset("middlebury", tmp_path, split="Q")[0]
    valid = item["valid"][0].numpy()
    assert not valid[0, :5].any() and not valid[5:8].any() and valid[10:].all()
    assert float(item["disp"][0, 0, 0]) == 0.0 and np.isfinite(item["disp"].numpy()).all()
    np.testing.assert_allclose(item["disp"][0].numpy()[valid], disp[valid])


def test_sceneflow_finalpass_layout_and_512_bound(tmp_path):
    rng = np.random.default_rng(2)
    things = tmp_path / "FlyingThings3D"
    for split in ("TRAIN", "TEST"):
        for side in ("left", "right"):
            write_image(things / "frames_finalpass" / split / "A" / "0000" / side / "0006.png", _img(rng))
        disp = rng.uniform(1, 100, size=(H, W)).astype(np.float32)
        disp[0, 0] = 600.0
        write_pfm(things / "disparity" / split / "A" / "0000" / "left" / "0006.pfm", disp)
    for side in ("left", "right"):
        write_image(tmp_path / "Monkaa" / "frames_finalpass" / "a_rain" / side / "0000.png", _img(rng))
    write_pfm(tmp_path / "Monkaa" / "disparity" / "a_rain" / "left" / "0000.pfm", np.ones((H, W), np.float32))
    assert len(StereoDataset("sceneflow", tmp_path, split="TRAIN")) == 2  # Things TRAIN + Monkaa
    test = StereoDataset("sceneflow", tmp_path, split="TEST")
    assert len(test) == 1 and not bool(test[0]["valid"][0, 0, 0]) and bool(test[0]["valid"][0, 1:].all())
    (tmp_path / "Monkaa" / "disparity" / "a_rain" / "left" / "0000.pfm").unlink()
    with pytest.raises(MochaInputError, match=r"0000.pfm does not exist"):
        StereoDataset("sceneflow", tmp_path, split="TRAIN")


def test_middlebury_v2_real_pairs_scale_and_mask():
    ds = StereoDataset("middlebury_v2", MB2)
    assert len(ds) == 4
    names = [Path(s[0]).parent.name for s in ds.samples]
    assert names == ["cones", "teddy", "tsukuba", "venus"]
    tsukuba = ds[2]
    raw = cv2.imread(str(MB2 / "tsukuba" / "disp3.pgm"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_allclose(tsukuba["disp"][0].numpy(), raw / 16.0)
    assert torch.equal(tsukuba["valid"][0], torch.from_numpy(raw > 0))
    # The GT explains the pair: warping the right image by it matches the left far better than zero disparity.
    from mocha_core.geometry import stereo_warp

    for item in (ds[0], tsukuba):
        left, right, d, v = item["left"][None], item["right"][None], item["disp"][None], item["valid"][None]
        warped, _ = stereo_warp(right, d)
        inner = v.clone()
        inner[..., :, :40] = False
        err_gt = (warped - left).abs().mean(1, keepdim=True)[inner].mean()
        err_zero = (right - left).abs().mean(1, keepdim=True)[inner].mean()
        assert err_gt < 0.5 * err_zero


def test_augmentor_crops_scales_disparity_and_is_deterministic():
    rng = np.random.default_rng(3)
    left = rng.uniform(0, 255, size=(80, 120, 3)).astype(np.float32)
    right = rng.uniform(0, 255, size=(80, 120, 3)).astype(np.float32)
    disp = np.full((80, 120), 10.0, np.float32)
    valid = np.ones((80, 120), bool)
    dense = StereoAugmentor(AugmentConfig(crop=(32, 64), eraser_size=(5, 10)))
    seen = set()
    for seed in range(6):
        a = dense(left, right, disp, valid, np.random.default_rng(seed))
        b = dense(left, right, disp, valid, np.random.default_rng(seed))
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        assert a[0].shape == (32, 64, 3) and a[1].shape == (32, 64, 3) and a[2].shape == (32, 64)
        assert a[0].min() >= 0 and a[0].max() <= 255
        # A constant disparity is multiplied by the horizontal scale, which lies in 2^[-0.4, 0.6].
        d = float(np.median(a[2]))
        assert 10 * 2 ** -0.41 <= d <= 10 * 2 ** 0.61
        seen.add(round(d, 3))
    assert len(seen) > 3
    # Sparse GT is moved, not interpolated: values stay those of the GT times the scale.
    sparse_valid = np.zeros((80, 120), bool)
    sparse_valid[::3, ::4] = True
    sparse = StereoAugmentor(AugmentConfig.sparse_defaults(crop=(32, 64)))
    for seed in range(4):
        _, _, d, v = sparse(left, right, np.where(sparse_valid, disp, 0), sparse_valid, np.random.default_rng(seed))
        assert v.mean() < 0.5 and np.unique(np.round(d[v], 4)).size == 1


def test_synthetic_stereo_scan_list_and_item_determinism(tmp_path):
    rng = np.random.default_rng(4)
    for scan in (1, 2):
        for view in range(2):
            d = tmp_path / "stereo" / f"scan{scan}" / f"{view:08d}"
            write_image(d / "im0.png", rng.integers(0, 256, size=(48, 80, 3), dtype=np.uint8))
            write_image(d / "im1.png", rng.integers(0, 256, size=(48, 80, 3), dtype=np.uint8))
            write_pfm(d / "disp0GT.pfm", np.full((48, 80), 6.0, np.float32))
    assert len(StereoDataset("synthetic", tmp_path)) == 4
    ds = StereoDataset("synthetic", tmp_path, scenes=[2], augment=AugmentConfig(crop=(32, 64), eraser_size=(4, 8)),
                       seed=5)
    assert len(ds) == 2
    a, b = ds[1], ds[1]
    assert all(torch.equal(a[k], b[k]) for k in a)
    ds.set_epoch(1)
    assert not torch.equal(ds[1]["left"], a["left"])
    with pytest.raises(MochaInputError, match="scan3 is in the scan list but not in the dataset"):
        StereoDataset("synthetic", tmp_path, scenes=[2, 3])
