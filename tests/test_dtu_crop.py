"""Training crops of ``DTUTrainDataset`` on a tiny ``mocha synth`` root: a crop is a slice of the uncropped
item with K moved by ``crop_intrinsics``, the geometry still holds, the offset is deterministic per
(seed, epoch, index) and drawn last, and bad crop sizes are refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mocha_core.geometry import crop_intrinsics
from mocha_mvs.config import config_from_dict
from mocha_mvs.data.dtu import DTUTrainDataset, DTUTrainLayout
from mocha_mvs.data.synthetic import generate_scan, layouts
from mocha_mvs.engine.config import TrainConfig
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io import read_pfm

W, H, V, SCAN, LIGHT = 128, 96, 6, 1, 3
CROP = (64, 96)  # (H, W)
REPO = Path(__file__).resolve().parents[1]
# The synthetic root read at full resolution (as configs/instant/mvs.yaml): K of Cameras/, Depths_raw/.
LAYOUT = DTUTrainLayout(cam_dir="Cameras", intrinsics_scale=1.0,
                        depth_file="Depths_raw/scan{scan}/depth_map_{view:04d}.pfm",
                        mask_file="Depths_raw/scan{scan}/depth_visual_{view:04d}.png")


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_crop")
    generate_scan(out, SCAN, size=(W, H), num_views=V, seed=4, workers=1, train_only=True, lights=(LIGHT,))
    return out


def _ds(root, **kw) -> DTUTrainDataset:
    kw.setdefault("robust", True)
    return DTUTrainDataset(root, [SCAN], num_views=3, lights=[LIGHT], seed=5, layout=LAYOUT, top_k=5, **kw)


def _offset(item) -> tuple[int, int]:
    return item["meta"]["crop_x0"], item["meta"]["crop_y0"]


def _to_source(item, s: int, u: np.ndarray, v: np.ndarray, z: np.ndarray, K_ref, K_src):
    """Reference pixels (u, v) at depth z, back-projected with K_ref, into source s with K_src: (2 x N, N)."""
    T = item["cam_T_world"].double().numpy()
    ray = np.linalg.inv(K_ref) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    src_T_ref = T[s] @ np.linalg.inv(T[0])
    X = src_T_ref[:3, :3] @ (ray * z) + src_T_ref[:3, 3:]
    p = K_src @ X
    return p[:2] / p[2], X[2]


@pytest.mark.parametrize("robust", [True, False])
def test_crop_is_the_slice_of_the_uncropped_item(root, robust):
    full, cropped = _ds(root, robust=robust), _ds(root, robust=robust, crop=CROP)
    offsets = set()
    for index in range(len(full)):
        a, b = full[index], cropped[index]
        x0, y0 = _offset(b)
        offsets.add((x0, y0))
        ys, xs = slice(y0, y0 + CROP[0]), slice(x0, x0 + CROP[1])
        assert b["images"].shape == (3, 3, *CROP)
        assert torch.equal(b["images"], a["images"][..., ys, xs])  # same views, same colour jitter
        assert torch.equal(b["depth"], a["depth"][..., ys, xs]) and torch.equal(b["mask"], a["mask"][..., ys, xs])
        torch.testing.assert_close(b["intrinsics"], crop_intrinsics(a["intrinsics"], x0, y0), rtol=0, atol=1e-4)
        for key in ("cam_T_world", "depth_min", "depth_max", "view_ids"):
            assert torch.equal(b[key], a[key]), key  # same scene scale and sources
        assert b["mask"].any()
    if robust:
        assert len(offsets) > 2 and all(0 <= x <= W - CROP[1] and 0 <= y <= H - CROP[0] for x, y in offsets)
    else:
        assert offsets == {((W - CROP[1]) // 2, (H - CROP[0]) // 2)}  # the centre crop


def test_cropped_gt_depth_reprojects_like_the_uncropped_one(root):
    # No scene-scale augmentation here, so the items' depths can be checked against the sources' GT files.
    full, cropped = _ds(root, robust=False), _ds(root, robust=False, crop=CROP)
    for index in (0, 3):
        a, b = full[index], cropped[index]
        x0, y0 = _offset(b)
        Kc, Kf = b["intrinsics"].double().numpy(), a["intrinsics"].double().numpy()
        v, u = np.nonzero(b["mask"][0].numpy())
        z = b["depth"][0].double().numpy()[v, u]
        for s in (1, 2):
            pc, zc = _to_source(b, s, u, v, z, Kc[0], Kc[s])
            pf, zf = _to_source(a, s, u + x0, v + y0, z, Kf[0], Kf[s])
            np.testing.assert_allclose(pc + np.array([[x0], [y0]]), pf, atol=1e-3)
            np.testing.assert_allclose(zc, zf, rtol=1e-9)
            # ... and lands where the source's own GT depth agrees (away from occlusions).
            src_depth = read_pfm(layouts.depth_raw_path(root, SCAN, int(b["view_ids"][s])))
            ix, iy = np.round(pf).astype(int)
            inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
            agree = np.abs(src_depth[iy[inside], ix[inside]] - zf[inside]) < 0.01 * zf[inside]
            assert inside.mean() > 0.5 and agree.mean() > 0.8


def test_crop_offset_is_deterministic_per_seed_epoch_and_index(root):
    ds = _ds(root, crop=CROP)
    first = [_offset(ds[i]) for i in range(len(ds))]
    again = _ds(root, crop=CROP)
    assert [_offset(again[i]) for i in range(len(ds))] == first
    assert torch.equal(ds[2]["images"], again[2]["images"])
    ds.set_epoch(1)
    assert [_offset(ds[i]) for i in range(len(ds))] != first
    val = _ds(root, robust=False, crop=CROP)
    val.set_epoch(3)
    assert {_offset(val[i]) for i in range(len(val))} == {(16, 16)}


def test_items_without_crop_are_unchanged(root):
    plain, none = _ds(root), _ds(root, crop=None)
    for index in (0, 4):
        a, b = plain[index], none[index]
        assert a["meta"] == b["meta"] == {"scan": SCAN, "light": LIGHT, "ref": a["meta"]["ref"]}
        for key in ("images", "intrinsics", "cam_T_world", "depth", "mask", "depth_min", "view_ids"):
            assert torch.equal(a[key], b[key]), key
        assert a["images"].shape[-2:] == (H, W)


@pytest.mark.parametrize("crop, message", [
    ((60, 96), r"crop \(H, W\) = \(60, 96\): height and width must be positive multiples of 32"),
    ((64, 100), "multiples of 32"),
    ((0, 32), "multiples of 32"),
    ((128, 96), r"crop \(H, W\) = \(128, 96\): larger than the 128x96 image"),
    ((64, 160), "larger than the 128x96 image"),
    ((64,), r"expected \(H, W\)"),
])
def test_bad_crop_sizes_are_refused(root, crop, message):
    with pytest.raises(MochaInputError, match=message):
        _ds(root, crop=crop)


def test_training_config_wires_crop_and_val_crop(root):
    from mocha_mvs.engine.tasks import MVSTask

    layout = {"cam_dir": "Cameras", "intrinsics_scale": 1.0, "depth_file": LAYOUT.depth_file,
              "mask_file": LAYOUT.mask_file}

    def task(**data):
        cfg = config_from_dict(TrainConfig, {"data": {"root": str(root), "train_scans": [SCAN], "val_scans": [SCAN],
                                                      "num_views": 3, "lights": [LIGHT], "layout": layout, **data}})
        return MVSTask(cfg, str(REPO / "configs" / "mvs" / "tiny_cpu.yaml"))

    train, val = task(crop=list(CROP)).datasets()
    assert train.crop == CROP and val.crop is None
    assert train[0]["images"].shape[-2:] == CROP and val[0]["images"].shape[-2:] == (H, W)
    train, val = task(val_crop=[32, 64]).datasets()
    assert train.crop is None and val[0]["images"].shape[-2:] == (32, 64)
    with pytest.raises(MochaInputError, match=r"data.crop: expected \[\] \(full images\) or \[H, W\], got \[64\]"):
        task(crop=[64]).datasets()
