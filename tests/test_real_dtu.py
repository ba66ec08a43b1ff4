"""The real DTU scan 24 sample in ../shared/data: every file parses, and the cameras are consistent
with the images (epipolar geometry against the object masks, the object centre inside every mask)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.ndimage import distance_transform_edt

from mocha_core import geometry as G
from mocha_mvs.io import read_cam, read_image, read_mask, read_pair
from mocha_mvs.io.scan import find_scan
from mocha_mvs.rig import principal_ray_check

DTU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dtu_scan24"
OFFICIAL_VIEW0_NEIGHBOURS = {10, 1, 9, 12, 11, 13, 2, 8, 14, 27}  # the official DTU pair.txt

pytestmark = pytest.mark.skipif(not DTU.is_dir(), reason="../shared/data/dtu_scan24 is not present")


@pytest.fixture(scope="module")
def scan():
    return find_scan(DTU / "quarter", pair_path=DTU / "pair.txt")


@pytest.fixture(scope="module")
def masks():
    return {v: read_mask(DTU / "quarter" / "masks" / f"{v:08d}.png") for v in range(49)}


def test_every_real_file_parses(scan):
    assert scan.view_ids == list(range(49))
    pairs = read_pair(DTU / "pair.txt", num_views=49)
    assert set(pairs.sources_of(0)) == OFFICIAL_VIEW0_NEIGHBOURS
    for v in range(49):
        quarter = scan.camera(v)
        full = read_cam(DTU / "cams_full" / f"{v:08d}_cam.txt")
        assert read_image(scan.images[v]).shape == (300, 400, 3)
        assert read_mask(DTU / "quarter" / "masks" / f"{v:08d}.png").shape == (300, 400)
        lo, hi = quarter.depth_range()
        assert 300 < lo < hi < 1100  # mm
        # The quarter-resolution K is the full-resolution K under our pixel-centre rule (cx/4 - 0.375).
        np.testing.assert_allclose(quarter.K, G.scale_intrinsics(full.K, 0.25, 0.25), atol=2e-4)
        np.testing.assert_allclose(quarter.cam_T_world, full.cam_T_world, atol=1e-5)
    for name in ("00000015", "00000022", "00000023"):
        assert read_image(DTU / "full_res" / "images" / f"{name}.png").shape == (1200, 1600, 3)


def test_object_centre_projects_inside_every_mask(scan, masks):
    centre = np.load(DTU / "cameras_sphere.npz")["scale_mat_0"][:3, 3]  # the object's bounding-sphere centre
    for v in range(49):
        cam = scan.camera(v)
        X = cam.R @ centre + cam.t
        u, w = (cam.K @ X)[:2] / X[2]
        lo, hi = cam.depth_range()
        assert lo < X[2] < hi
        assert masks[v][int(round(w)), int(round(u))], f"view {v}: object centre projects outside its mask"


def _epipolar_hit_rate(K_ref, ref_T_world, mask_ref, K_src, src_T_world, mask_src, samples=300, seed=0):
    """Of the object pixels of the reference view whose epipolar line enters the source image, the share
    whose line passes within 1 px of the source object mask (a true correspondence lies on the line and
    inside the mask, so this is ~1 for correct cameras)."""
    src_T_ref = G.relative_pose(torch.as_tensor(src_T_world)[None], torch.as_tensor(ref_T_world)[None])
    Fm = G.fundamental_matrix(torch.as_tensor(K_ref)[None], torch.as_tensor(K_src)[None], src_T_ref)[0].numpy()
    near_mask = distance_transform_edt(~mask_src) <= 1.0
    ys, xs = np.nonzero(mask_ref)
    pick = np.random.default_rng(seed).choice(len(xs), size=samples, replace=False)
    h, w = mask_src.shape
    t = np.linspace(0.0, 1.0, 4 * (h + w))
    entered = hits = 0
    for x, y in zip(xs[pick], ys[pick], strict=True):
        a, b, c = Fm @ np.array([x, y, 1.0])
        # Sample the line densely along whichever image axis it runs more along.
        if abs(b) > abs(a):
            us = t * (w - 1)
            vs = -(a * us + c) / b
        else:
            vs = t * (h - 1)
            us = -(b * vs + c) / a
        ok = (us >= 0) & (us <= w - 1) & (vs >= 0) & (vs <= h - 1)
        if not ok.any():
            continue  # the 3-D point is outside the source image: no evidence either way
        entered += 1
        hits += bool(near_mask[np.round(vs[ok]).astype(int), np.round(us[ok]).astype(int)].any())
    assert entered > samples // 2
    return hits / entered


def test_epipolar_geometry_between_view0_and_its_neighbours(scan, masks):
    ref = scan.camera(0)
    for v in scan.pairs.sources_of(0):
        src = scan.camera(v)
        rate = _epipolar_hit_rate(ref.K, ref.cam_T_world, masks[0], src.K, src.cam_T_world, masks[v])
        assert rate > 0.99, f"view {v}: only {rate:.0%} of view-0 object pixels have an epipolar line on the object"
        rc = principal_ray_check(ref.cam_T_world, src.cam_T_world)
        assert rc.depth_ref > 0 and rc.depth_src > 0 and rc.gap < 50.0


def _visual_hull_share(scan, masks, invert: bool) -> float:
    """Share of random points of the object's bounding sphere that project into all 49 object masks."""
    scale_mat = np.load(DTU / "cameras_sphere.npz")["scale_mat_0"]
    p = np.random.default_rng(0).uniform(-1, 1, size=(20000, 3))
    X_world = p[(p**2).sum(1) < 1] * scale_mat[0, 0] + scale_mat[:3, 3]
    count = np.zeros(len(X_world), dtype=int)
    for v in range(49):
        cam = scan.camera(v)
        T = np.linalg.inv(cam.cam_T_world) if invert else cam.cam_T_world
        X = X_world @ T[:3, :3].T + T[:3, 3]
        q = X @ cam.K.T
        u, w = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        ok = (X[:, 2] > 0) & (u >= 0) & (u <= 399) & (w >= 0) & (w <= 299)
        inside = np.zeros(len(X_world), dtype=bool)
        inside[ok] = masks[v][np.round(w[ok]).astype(int), np.round(u[ok]).astype(int)]
        count += inside
    return float((count == 49).mean())


def test_the_49_masks_carve_a_consistent_visual_hull(scan, masks):
    # With the right convention, a large part of the bounding sphere (the object) is inside every mask.
    # Negative control: the same files read as camera-to-world. The DTU rig is nearly symmetric under
    # that mix-up (small rotations, world origin near the cameras), and only image evidence exposes it.
    right = _visual_hull_share(scan, masks, invert=False)
    wrong = _visual_hull_share(scan, masks, invert=True)
    assert right > 0.10
    assert wrong < 0.25 * right
