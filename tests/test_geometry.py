"""mocha_core.geometry against float64 numpy references and analytic scenes.

Fixtures use H != W, cx != cy and non-identity, non-square K so that an x/y swap cannot hide.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mocha_core import geometry as G
from mocha_core.checks import ShapeError

H, W = 24, 40
K_NP = np.array([[52.0, 0.0, 21.3], [0.0, 47.0, 10.7], [0.0, 0.0, 1.0]])


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * angle)[0]


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


REF_T_WORLD = _pose(_rot(np.array([0.2, 1.0, 0.1]), 0.15), [3.0, -2.0, 1.0])
SRC_T_WORLD = _pose(_rot(np.array([1.0, -0.3, 0.4]), 0.1), [2.2, -1.5, 1.3])


# --- intrinsics and the pixel-centre convention ----------------------------------------------------

def test_scale_intrinsics_pixel_center_formula():
    K2 = G.scale_intrinsics(K_NP, 0.25, 0.5)
    assert K2[0, 0] == pytest.approx(13.0) and K2[1, 1] == pytest.approx(23.5)
    assert K2[0, 2] == pytest.approx(21.3 / 4 - 0.375) and K2[1, 2] == pytest.approx(10.7 / 2 - 0.25)
    plain = G.scale_intrinsics(_t(K_NP), 0.25, 0.5, pixel_center=False)
    assert plain[0, 2].item() == pytest.approx(21.3 / 4)
    assert K_NP[0, 2] == 21.3  # input untouched


def test_scale_intrinsics_matches_an_opencv_area_resize():
    # A small bright blob at a known sub-pixel position: after INTER_AREA downscaling, its centroid
    # must be where the scaled K projects the same 3-D point.
    big_h, big_w = 240, 320
    K_big = np.array([[400.0, 0, 161.7], [0, 380.0, 118.2], [0, 0, 1]])
    X = np.array([0.031, -0.022, 1.0])
    u, v = (K_big @ X)[:2] / X[2]
    yy, xx = np.mgrid[0:big_h, 0:big_w].astype(np.float64)
    blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0**2))
    small = cv2.resize(blob, (big_w // 4, big_h // 4), interpolation=cv2.INTER_AREA)
    sy, sx = np.mgrid[0:small.shape[0], 0:small.shape[1]].astype(np.float64)
    centroid = np.array([(sx * small).sum(), (sy * small).sum()]) / small.sum()
    K_small = G.scale_intrinsics(K_big, 0.25, 0.25)
    expected = (K_small @ X)[:2] / X[2]
    np.testing.assert_allclose(centroid, expected, atol=0.01)
    wrong = (G.scale_intrinsics(K_big, 0.25, 0.25, pixel_center=False) @ X)[:2]
    assert np.abs(centroid - wrong).max() > 0.3  # the plain rule is off by 0.375 px


def test_crop_intrinsics_shifts_principal_point():
    K2 = G.crop_intrinsics(K_NP, 5, 3)
    assert (K2[0, 2], K2[1, 2]) == pytest.approx((16.3, 7.7))
    assert K2[0, 0] == K_NP[0, 0]


# --- back-projection, projection, poses -------------------------------------------------------------

def test_backproject_project_round_trip():
    rng = np.random.default_rng(0)
    depth = _t(rng.uniform(2.0, 9.0, size=(2, 1, H, W)))
    K = _t(np.stack([K_NP, G.scale_intrinsics(K_NP, 1.1, 0.9)]))
    pts = G.backproject(depth, K)  # 2 x 3 x H x W
    assert torch.allclose(pts[:, 2:], depth)
    uv, z = G.project(pts.reshape(2, 3, -1), K)
    grid = G.pixel_grid(H, W, dtype=torch.float64)[:2]
    assert torch.allclose(uv, grid.expand(2, 2, H * W), atol=1e-10)
    assert torch.allclose(z.reshape(2, 1, H, W), depth)


def test_backproject_matches_numpy_reference():
    depth = np.random.default_rng(1).uniform(1, 5, size=(H, W))
    ref = np.zeros((3, H, W))
    Kinv = np.linalg.inv(K_NP)
    for y in range(H):
        for x in range(W):
            ref[:, y, x] = depth[y, x] * (Kinv @ np.array([x, y, 1.0]))
    out = G.backproject(_t(depth)[None, None], _t(K_NP)[None])[0].numpy()
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


def test_relative_pose_and_inverse():
    ref, src = _t(REF_T_WORLD)[None], _t(SRC_T_WORLD)[None]
    src_T_ref = G.relative_pose(src, ref)
    np.testing.assert_allclose(src_T_ref[0].numpy(), SRC_T_WORLD @ np.linalg.inv(REF_T_WORLD), atol=1e-12)
    np.testing.assert_allclose((G.invert_pose(ref) @ ref)[0].numpy(), np.eye(4), atol=1e-12)
    X = _t(np.random.default_rng(2).normal(size=(1, 3, 10)))
    via_world = G.transform_points(src, G.transform_points(G.invert_pose(ref), X))
    assert torch.allclose(G.transform_points(src_T_ref, X), via_world, atol=1e-12)


# --- depth hypotheses ----------------------------------------------------------------------------

def test_inverse_depth_hypotheses_far_to_near_uniform_in_inverse_depth():
    d = G.inverse_depth_hypotheses(_t([425.0, 2.0]), _t([935.0, 10.0]), 64)
    assert d.shape == (2, 64)
    assert d[0, 0].item() == pytest.approx(935.0) and d[0, -1].item() == pytest.approx(425.0)
    inv = 1.0 / d
    steps = inv[:, 1:] - inv[:, :-1]
    assert torch.allclose(steps, steps[:, :1].expand_as(steps), rtol=1e-9)
    assert bool((d[:, 1:] < d[:, :-1]).all())


# --- plane-sweep warping -------------------------------------------------------------------------

def _bilinear_zeros(img: np.ndarray, x: float, y: float) -> np.ndarray:
    """Reference bilinear sample of C x H x W at (x, y), zero outside (grid_sample zeros padding)."""
    c, h, w = img.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(c)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= xx < w and 0 <= yy < h:
                out += wx * wy * img[:, yy, xx]
    return out


def test_plane_sweep_warp_matches_numpy_reference():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(3, H, W))
    K_src = G.scale_intrinsics(K_NP, 1.05, 0.95)
    src_T_ref = SRC_T_WORLD @ np.linalg.inv(REF_T_WORLD)
    depths = np.array([1.5, 3.0, 8.0])
    out = G.plane_sweep_warp(_t(src)[None], _t(K_src)[None], _t(K_NP)[None], _t(src_T_ref)[None],
                             _t(depths)[None])[0].numpy()  # C x D x H x W
    Kinv = np.linalg.inv(K_NP)
    for di, d in enumerate(depths):
        for y in range(0, H, 3):
            for x in range(0, W, 3):
                X = src_T_ref[:3, :3] @ (d * Kinv @ [x, y, 1.0]) + src_T_ref[:3, 3]
                q = K_src @ X
                expected = _bilinear_zeros(src, q[0] / q[2], q[1] / q[2])
                np.testing.assert_allclose(out[:, di, y, x], expected, atol=1e-10)


def _plane_scene(K: np.ndarray, cam_T_world: np.ndarray, h: int, w: int):
    """Depth and image of the textured world plane Z = 10 seen by a camera (exact ray casting)."""
    world_T_cam = np.linalg.inv(cam_T_world)
    centre = world_T_cam[:3, 3]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays_cam = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)])
    rays_world = world_T_cam[:3, :3] @ rays_cam
    s = (10.0 - centre[2]) / rays_world[2]  # camera z of the hit, since rays_cam has z = 1
    hit = centre[:, None] + s * rays_world
    texture = np.sin(0.9 * hit[0]) * np.cos(0.7 * hit[1]) + 0.3 * np.sin(0.5 * hit[0] + 0.4 * hit[1])
    return s.reshape(h, w), texture.reshape(h, w)


def test_warp_at_true_depth_reproduces_reference_view():
    h, w = 60, 90
    K_ref = np.array([[80.0, 0, 44.1], [0, 76.0, 31.3], [0, 0, 1]])
    K_src = np.array([[70.0, 0, 47.2], [0, 72.0, 28.9], [0, 0, 1]])
    ref_T_world = _pose(_rot(np.array([0.3, 1.0, 0.0]), 0.05), [0.5, -0.2, 0.0])
    src_T_world = _pose(_rot(np.array([1.0, 0.2, 0.1]), 0.08), [-0.6, 0.4, 0.3])
    depth_ref, img_ref = _plane_scene(K_ref, ref_T_world, h, w)
    _, img_src = _plane_scene(K_src, src_T_world, h, w)
    src_T_ref = _t(src_T_world @ np.linalg.inv(ref_T_world))[None]
    warped, valid = G.warp_by_depth(_t(img_src)[None, None], _t(K_src)[None], _t(K_ref)[None], src_T_ref,
                                    _t(depth_ref)[None, None])
    err = (warped[0, 0] - _t(img_ref)).abs()[valid[0, 0]]
    assert valid.float().mean() > 0.5
    assert err.median() < 0.01  # bilinear interpolation error of a smooth texture
    wrong, _ = G.warp_by_depth(_t(img_src)[None, None], _t(K_src)[None], _t(K_ref)[None], src_T_ref,
                               _t(depth_ref * 1.2)[None, None])
    assert (wrong[0, 0] - _t(img_ref)).abs()[valid[0, 0]].median() > 10 * err.median()


def test_translation_shifts_warp_by_f_tx_over_z():
    # Source camera = reference moved by tx along its x axis: a point at depth z appears f*tx/z px to the left.
    src = torch.arange(W, dtype=torch.float64).expand(1, 1, H, W).clone()  # value = column index
    src_T_ref = torch.eye(4, dtype=torch.float64)[None].clone()
    tx, z = 0.4, 5.0
    src_T_ref[0, 0, 3] = -tx
    K = _t(K_NP)[None]
    out = G.plane_sweep_warp(src, K, K, src_T_ref, _t([[z]]))[0, 0, 0]
    shift = K_NP[0, 0] * tx / z
    cols = torch.arange(W, dtype=torch.float64)
    inside = (cols - shift >= 0)
    assert torch.allclose(out[:, inside], (cols - shift)[inside].expand(H, -1), atol=1e-9)


def test_points_behind_the_source_camera_sample_zero():
    src = torch.ones(1, 2, H, W, dtype=torch.float64)
    src_T_ref = _t(_pose(_rot(np.array([0.0, 1.0, 0.0]), np.pi), [0, 0, 0]))[None]  # looking backwards
    out, mask = G.plane_sweep_warp(src, _t(K_NP)[None], _t(K_NP)[None], src_T_ref, _t([[2.0, 4.0]]),
                                   return_mask=True)
    assert not mask.any() and torch.count_nonzero(out) == 0 and torch.isfinite(out).all()


def test_plane_sweep_warp_gradcheck():
    rng = np.random.default_rng(4)
    src = _t(rng.normal(size=(1, 2, 6, 7))).requires_grad_()
    depth = _t(rng.uniform(2.0, 3.0, size=(1, 2, 6, 7))).requires_grad_()
    K = _t([[[6.0, 0, 3.1], [0, 5.5, 2.7], [0, 0, 1]]])
    src_T_ref = _t(_pose(_rot(np.array([0.1, 1.0, 0.0]), 0.02), [0.05, 0.02, 0.0]))[None]
    assert torch.autograd.gradcheck(lambda s, d: G.plane_sweep_warp(s, K, K, src_T_ref, d), (src, depth))


# --- stereo ---------------------------------------------------------------------------------------

def test_disparity_depth_round_trip_and_invalid():
    disp = _t([[[[2.0, 0.0], [-1.0, 8.0]]]])
    depth = G.disparity_to_depth(disp, 100.0, 0.5)
    assert depth.flatten().tolist() == [25.0, 0.0, 0.0, 6.25]
    back = G.depth_to_disparity(depth, 100.0, 0.5)
    assert back.flatten().tolist() == [2.0, 0.0, 0.0, 8.0]
    per_batch = G.disparity_to_depth(disp.expand(2, 1, 2, 2), _t([100.0, 50.0]), 0.5)
    assert per_batch[1, 0, 0, 0].item() == 12.5


def test_fronto_parallel_plane_gives_disparity_f_b_over_z():
    # Rectified pair, right camera at +b along x: a plane at depth z has disparity f*b/z, and
    # warping the right image with it gives back the left image.
    f, b, z = K_NP[0, 0], 0.3, 4.0
    left_T_world = np.eye(4)
    right_T_world = _pose(np.eye(3), [-b, 0, 0])
    _, left = _plane_scene(K_NP, _pose(np.eye(3), [0, 0, -(10.0 - z)]) @ left_T_world, H, W)
    _, right = _plane_scene(K_NP, _pose(np.eye(3), [0, 0, -(10.0 - z)]) @ right_T_world, H, W)
    disp = torch.full((1, 1, H, W), f * b / z, dtype=torch.float64)
    warped, valid = G.stereo_warp(_t(right)[None, None], disp)
    err = (warped - _t(left)[None, None]).abs()[valid]
    assert valid.float().mean() > 0.7 and err.max() < 0.02
    assert G.disparity_to_depth(disp, f, b).flatten()[0].item() == pytest.approx(z)


def test_fundamental_matrix_holds_for_reprojected_points():
    K_src = G.scale_intrinsics(K_NP, 1.1, 0.9)
    src_T_ref = _t(SRC_T_WORLD @ np.linalg.inv(REF_T_WORLD))[None]
    depth = _t(np.random.default_rng(5).uniform(2, 8, size=(1, 1, H, W)))
    uv, _ = G.reproject_depth(depth, _t(K_NP)[None], _t(K_src)[None], src_T_ref)
    Fm = G.fundamental_matrix(_t(K_NP)[None], _t(K_src)[None], src_T_ref)[0]
    x_ref = G.pixel_grid(H, W, dtype=torch.float64)
    x_src = torch.cat([uv.reshape(2, -1), torch.ones(1, H * W, dtype=torch.float64)])
    residual = (x_src * (Fm @ x_ref)).sum(0) / torch.linalg.norm((Fm @ x_ref)[:2], dim=0)  # px from the line
    assert residual.abs().max() < 1e-9


# --- shape guards ---------------------------------------------------------------------------------

@pytest.mark.parametrize("call", [
    lambda: G.backproject(torch.ones(1, H, W), torch.eye(3)[None]),
    lambda: G.backproject(torch.ones(2, 1, H, W), torch.eye(3)[None].expand(3, 3, 3)),
    lambda: G.project(torch.ones(1, 4, 5), torch.eye(3)[None]),
    lambda: G.relative_pose(torch.eye(4)[None], torch.eye(3)[None]),
    lambda: G.plane_sweep_warp(torch.ones(1, 2, 4, 4), torch.eye(3)[None], torch.eye(3)[None],
                               torch.eye(4)[None], torch.ones(2, 3)),
    lambda: G.stereo_warp(torch.ones(1, 3, 4, 5), torch.ones(1, 1, 4, 6)),
])
def test_shape_errors(call):
    with pytest.raises(ShapeError):
        call()
