"""Issue 3: synthetic DTU-format scenes (``mocha synth``): exact GT, layouts, determinism, view selection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from scipy.spatial import cKDTree

from mocha_core.geometry import crop_intrinsics, relative_pose, reproject_depth, scale_intrinsics, stereo_warp
from mocha_mvs.cli import main
from mocha_mvs.data.synthetic import generate_scan, layouts
from mocha_mvs.data.synthetic.evalgt import STL_MIN_DIST_MM, greedy_thin
from mocha_mvs.data.synthetic.generate import dataset_rig
from mocha_mvs.data.synthetic.matfile import write_mat
from mocha_mvs.data.synthetic.render import NUM_LIGHTS, TEST_LIGHT, Renderer
from mocha_mvs.data.synthetic.scene import TARGET_SCENE, WORLD_T_SCENE, make_scene
from mocha_mvs.data.view_selection import angle_weight, project_visibility, select_views, view_selection_scores
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io import DepthLine, read_cam, read_image, read_mask, read_pair, read_pfm, read_ply
from mocha_mvs.io.cams import MVSNET_CAM_NUM_PLANES
from mocha_mvs.io.scan import find_scan

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DTU = SHARED / "data" / "dtu_scan24"
OFFICIAL_VIEW0 = {10, 1, 9, 12, 11, 13, 2, 8, 14, 27}
W, H, V, SEED, SCAN = 96, 72, 10, 7, 3


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    summary = generate_scan(root, SCAN, size=(W, H), num_views=V, seed=SEED, stereo=True, workers=2)
    return root, summary


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


# ---------------------------------------------------------------------------------------------- view selection
def test_angle_weight_is_the_mvsnet_piecewise_gaussian():
    g = angle_weight(np.array([5.0, 4.0, 15.0, 0.0, 25.0]))
    np.testing.assert_allclose(g, [1.0, np.exp(-0.5), np.exp(-0.5), np.exp(-12.5), np.exp(-2.0)])


def test_select_views_ranks_by_score_and_breaks_ties_by_id():
    s = np.array([[0, 3, 5, 5], [3, 0, 1, 2], [5, 1, 0, 4], [5, 2, 4, 0]], dtype=float)
    pairs = select_views(s, num_sources=2)
    assert pairs.sources[0] == [2, 3] and pairs.scores[0] == [5.0, 5.0]
    assert pairs.sources[1] == [0, 3]
    assert pairs.sources[2] == [0, 3]


def test_view_selection_on_real_dtu_cameras_gives_the_official_view0_neighbours():
    # No SfM points ship with the sample, so make them: points of the object's bounding sphere
    # (cameras_sphere.npz) that fall inside at least 80 % of the 49 object masks (a visual hull).
    scale = np.load(DTU / "cameras_sphere.npz")["scale_mat_0"]
    center, radius = scale[:3, 3], scale[0, 0]
    cams = [read_cam(DTU / "quarter" / "cams" / f"{v:08d}_cam.txt") for v in range(49)]
    masks = [read_mask(DTU / "quarter" / "masks" / f"{v:08d}.png") for v in range(49)]
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    pts = center + d / np.linalg.norm(d, axis=1, keepdims=True) * radius * rng.random((20000, 1)) ** (1 / 3)
    seen = np.stack([project_visibility(pts, c.K, c.cam_T_world, 400, 300, mask=m) for c, m in zip(cams, masks,
                                                                                               strict=True)])
    keep = seen.mean(axis=0) >= 0.8
    assert keep.sum() > 1000
    scores = view_selection_scores(np.array([c.center_world for c in cams]), pts[keep], seen[:, keep])
    np.testing.assert_allclose(scores, scores.T)
    pairs = select_views(scores, num_sources=10)
    assert set(pairs.sources[0]) == OFFICIAL_VIEW0
    # The official file lists the same set for view 0 and a similar one for view 1 (>= 8 shared).
    official = read_pair(DTU / "pair.txt")
    assert len(set(pairs.sources[1]) & set(official.sources_of(1))) >= 8


# ---------------------------------------------------------------------------------------------- rig, scenes
def test_rig_is_dtu_like():
    rig = dataset_rig((400, 300), 49, seed=0)
    assert len(rig) == 49
    np.testing.assert_allclose(rig.K, read_cam(DTU / "quarter" / "cams" / "00000000_cam.txt").K, atol=1e-3)
    target = WORLD_T_SCENE[:3, :3] @ TARGET_SCENE + WORLD_T_SCENE[:3, 3]
    dist = np.linalg.norm(rig.centers - target, axis=1)
    assert 500 < dist.min() and dist.max() < 800
    axes = rig.cam_T_world[:, 2, :3]  # optical axes (world), rows of R
    to_target = (target - rig.centers) / dist[:, None]
    assert np.degrees(np.arccos(np.clip(np.sum(axes * to_target, 1), -1, 1))).max() < 8.0
    for T in rig.cam_T_world:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) > 0
    # Serpentine rows as DTU: consecutive views within a row are ~10 degrees apart.
    dirs = (rig.centers - target) / dist[:, None]
    steps = np.degrees(np.arccos(np.clip(np.sum(dirs[1:] * dirs[:-1], 1), -1, 1)))
    row_ends = np.cumsum([5, 6, 8, 9, 10])  # first view of each new row
    within = np.delete(steps, row_ends - 1)
    assert 8.0 < within.min() and within.max() < 13.0
    # Its MVSNet view selection picks most of DTU's official view-0 neighbours.
    pts = np.random.default_rng(0).normal(size=(3000, 3)) * 40.0 + target
    vis = np.stack([project_visibility(pts, rig.K, T, 400, 300) for T in rig.cam_T_world])
    pairs = select_views(view_selection_scores(rig.centers, pts, vis))
    assert len(set(pairs.sources[0]) & OFFICIAL_VIEW0) >= 7


def test_hard_profile_adds_thin_structures_and_bad_profiles_are_refused():
    names = [ob.name for ob in make_scene(5, "hard").objects]
    assert names[0] == "ground" and names.count("rod") == 2 and "plate" in names
    thin = [ob for ob in make_scene(5, "hard").objects if ob.name == "rod"]
    for ob in thin:  # every vertex within 2.5 mm of the rod's axis
        v = ob.mesh.vertices - ob.mesh.vertices.mean(axis=0)
        axis = np.linalg.svd(v, full_matrices=False)[2][0]
        assert np.linalg.norm(v - np.outer(v @ axis, axis), axis=1).max() <= 2.5 + 1e-9
    default = [ob.name for ob in make_scene(5, "default").objects]
    assert 2 <= len(default) - 1 <= 10 and not {"rod", "plate", "ring"} & set(default)
    with pytest.raises(MochaInputError):
        make_scene(5, "extreme")


# ---------------------------------------------------------------------------------------------- layouts
def test_layouts_parse_with_the_project_readers(synth):
    root, summary = synth
    assert summary.num_views == V
    scan = find_scan(layouts.test_scan_dir(root, SCAN))  # checks K against every image size
    assert scan.view_ids == list(range(V))
    pairs = read_pair(layouts.test_pair_path(root, SCAN), num_views=V)
    assert all(len(s) == min(10, V - 1) for s in pairs.sources)
    rig_pairs = read_pair(layouts.train_pair_path(root), num_views=V)
    assert len(rig_pairs) == V
    for v in range(V):
        test_cam = read_cam(layouts.test_cam_path(root, SCAN, v), expect_depth_line=DepthLine.MIN_MAX)
        full = read_cam(layouts.cam_path(root, v), expect_depth_line=DepthLine.MIN_INTERVAL)
        train = read_cam(layouts.train_cam_path(root, v), expect_depth_line=DepthLine.MIN_INTERVAL)
        np.testing.assert_allclose(test_cam.cam_T_world, full.cam_T_world, atol=1e-9)
        np.testing.assert_allclose(train.K, scale_intrinsics(full.K, 0.25, 0.25), rtol=1e-9)
        assert read_image(layouts.test_image_path(root, SCAN, v)).shape == (H, W, 3)
        for light in range(NUM_LIGHTS):
            assert read_image(layouts.rect_path(root, SCAN, v, light)).shape == (H, W, 3)
        assert read_pfm(layouts.depth_path(root, SCAN, v)).shape == (H // 4, W // 4)
        assert read_mask(layouts.depth_visual_path(root, SCAN, v)).shape == (H // 4, W // 4)
        raw = read_pfm(layouts.depth_raw_path(root, SCAN, v))
        assert raw.shape == (H, W)
        np.testing.assert_array_equal(read_mask(layouts.depth_raw_visual_path(root, SCAN, v)), raw > 0)
    assert np.array_equal(read_image(layouts.test_image_path(root, SCAN, 0)),
                          read_image(layouts.rect_path(root, SCAN, 0, TEST_LIGHT)))
    stl = read_ply(layouts.stl_path(root, SCAN))
    assert stl.xyz.dtype == np.float32 and len(stl) == summary.stl_points > 10000
    mask = scipy.io.loadmat(layouts.obsmask_path(root, SCAN))
    assert mask["ObsMask"].ndim == 3 and mask["BB"].shape == (2, 3) and mask["Res"].shape == (1, 1)
    assert mask["BB"].dtype == np.float64 and mask["Res"].dtype == np.float64
    assert scipy.io.loadmat(layouts.plane_path(root, SCAN))["P"].shape == (4, 1)
    assert layouts.stl_path(root, SCAN).name == f"stl{SCAN:03d}_total.ply"
    assert layouts.obsmask_path(root, SCAN).name == f"ObsMask{SCAN}_10.mat"
    assert layouts.plane_path(root, SCAN).name == f"Plane{SCAN}.mat"


def test_training_depth_maps_are_the_quarter_size_render_of_the_same_cameras(synth):
    root, _ = synth
    small = read_pfm(layouts.depth_path(root, SCAN, 0))
    raw = read_pfm(layouts.depth_raw_path(root, SCAN, 0))
    # Pixel (i, j) of the 1/4 map is centred at full-size pixel (4i + 1.5, 4j + 1.5), the centre of
    # the 2x2 middle of each 4x4 block: their mean depth agrees wherever the block sees one surface.
    block = raw.reshape(H // 4, 4, W // 4, 4)
    centre = block[:, 1:3, :, 1:3].mean(axis=(1, 3))
    lo = block.min(axis=(1, 3))
    smooth = (lo > 0) & (block.max(axis=(1, 3)) - lo < 0.03 * lo)
    assert smooth.mean() > 0.5
    diff = np.abs(small - centre)[smooth]
    assert np.median(diff) < 0.05 and np.quantile(diff, 0.9) < 0.2


# ---------------------------------------------------------------------------------------------- GT geometry
def _fwd_bwd_error(depth_ref, depth_src, K, ref_T_world, src_T_world):
    """Pixel error of ref -> src -> ref round trips through both GT depth maps (mutually visible pixels)."""
    h, w = depth_ref.shape
    src_T_ref = relative_pose(_t(src_T_world)[None], _t(ref_T_world)[None])
    uv, z = reproject_depth(_t(depth_ref)[None, None], _t(K)[None], _t(K)[None], src_T_ref)
    grid = torch.stack([uv[:, 0] / ((w - 1) / 2) - 1, uv[:, 1] / ((h - 1) / 2) - 1], dim=-1)
    d_src = torch.nn.functional.grid_sample(_t(depth_src)[None, None], grid, align_corners=True)
    back, _ = reproject_depth(d_src, _t(K)[None], _t(K)[None], torch.linalg.inv(src_T_ref))
    # reproject_depth lifts the src *pixel grid*; lift the sampled sub-pixel positions instead.
    pts = torch.linalg.solve(_t(K)[None], torch.cat([uv, torch.ones_like(uv[:, :1])], 1).reshape(1, 3, -1))
    pts = pts * d_src.reshape(1, 1, -1)
    ref_T_src = torch.linalg.inv(src_T_ref)
    pr = ref_T_src[:, :3, :3] @ pts + ref_T_src[:, :3, 3:]
    pix = (_t(K)[None] @ pr)
    pix = (pix[:, :2] / pix[:, 2:]).reshape(1, 2, h, w)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    err = torch.hypot(pix[0, 0] - xs, pix[0, 1] - ys)
    inside = (uv[0, 0] >= 0) & (uv[0, 0] <= w - 1) & (uv[0, 1] >= 0) & (uv[0, 1] <= h - 1)
    ok = (_t(depth_ref) > 0) & inside & (d_src[0, 0] > 0) & ((z[0, 0] - d_src[0, 0]).abs() < 0.01 * d_src[0, 0])
    del back
    return err[ok].numpy(), float(ok.double().mean())


def test_gt_depth_reprojects_between_neighbouring_views(synth):
    root, _ = synth
    scan = find_scan(layouts.test_scan_dir(root, SCAN))
    for ref in (0, V // 2):
        src = scan.pairs.sources_of(ref)[0]
        cr, cs = scan.camera(ref), scan.camera(src)
        err, share = _fwd_bwd_error(read_pfm(layouts.depth_raw_path(root, SCAN, ref)),
                                    read_pfm(layouts.depth_raw_path(root, SCAN, src)), cr.K, cr.cam_T_world,
                                    cs.cam_T_world)
        assert share > 0.3, f"views {ref}/{src} share too few pixels ({share:.2f})"
        assert np.median(err) <= 0.5, f"views {ref}/{src}: median round-trip error {np.median(err):.3f} px"


def test_gt_depth_lies_inside_every_camera_depth_range(synth):
    root, summary = synth
    for v in range(V):
        d = read_pfm(layouts.depth_raw_path(root, SCAN, v))
        lo, hi = read_cam(layouts.test_cam_path(root, SCAN, v)).depth_range()
        assert (lo, hi) == summary.test_depth_range
        assert lo < d[d > 0].min() and d.max() < hi
        lo2, hi2 = read_cam(layouts.cam_path(root, v)).depth_range(cam_num_planes=MVSNET_CAM_NUM_PLANES)
        assert lo2 < d[d > 0].min() and d.max() < hi2 + 1e-6
    assert summary.gt_depth_range[0] - summary.test_depth_range[0] >= 10.0  # the documented 10 mm margin


def test_stl_points_lie_on_the_gt_depth_surfaces(synth):
    root, summary = synth
    stl = read_ply(layouts.stl_path(root, SCAN)).xyz.astype(np.float64)
    rig = dataset_rig((W, H), V, SEED)
    # Back-project GT depth at DTU's full 1600x1200 (0.22 mm pixels; the central 480x360 window) for
    # two views and measure each visible STL point's distance to the nearest back-projected point.
    renderer = Renderer(make_scene(_scene_seed(), "default"))
    big = rig.resized((1600, 1200))
    K_big = crop_intrinsics(big.K, 560, 420)
    for v in (0, V - 1):
        T = big.cam_T_world[v]
        depth = renderer.depth_map(K_big, T, 480, 360)
        ys, xs = np.nonzero(depth > 0)
        rays = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(K_big).T * depth[ys, xs][:, None]
        world = (rays - T[:3, 3]) @ T[:3, :3]
        vis = project_visibility(stl, K_big, T, 480, 360, depth=depth, rel_tol=0.002)
        assert vis.sum() > 1000
        dist, _ = cKDTree(world).query(stl[vis])
        assert np.median(dist) <= 0.3, f"view {v}: median distance {np.median(dist):.3f} mm"
        # And against the written (tiny) depth maps, along each pixel ray with bilinear depth.
        small = read_pfm(layouts.depth_raw_path(root, SCAN, v))
        Ks = rig.K
        cam = stl[vis] @ T[:3, :3].T + T[:3, 3]
        uv = cam @ Ks.T
        uv = uv[:, :2] / uv[:, 2:]
        grid = torch.as_tensor(np.stack([uv[:, 0] / ((W - 1) / 2) - 1, uv[:, 1] / ((H - 1) / 2) - 1], 1))
        dz = torch.nn.functional.grid_sample(_t(small)[None, None], grid.reshape(1, 1, -1, 2),
                                             align_corners=True).reshape(-1).numpy()
        ok = dz > 0
        assert np.median(np.abs(dz[ok] - cam[ok, 2])) <= 0.3


def _scene_seed() -> int:
    return int(np.random.SeedSequence([SEED, SCAN]).generate_state(1)[0])


def test_stl_is_thinned_at_0_2_mm(synth):
    root, _ = synth
    stl = read_ply(layouts.stl_path(root, SCAN)).xyz.astype(np.float64)
    tree = cKDTree(stl)
    assert len(tree.query_pairs(STL_MIN_DIST_MM)) == 0
    some = stl[np.random.default_rng(0).choice(len(stl), 20000, replace=False)]
    d, _ = tree.query(some, k=2)
    assert np.median(d[:, 1]) < 0.5  # dense: about 5 points per mm^2


def test_greedy_thin_equals_the_sequential_rule():
    rng = np.random.default_rng(3)
    pts = rng.random((3000, 3)) * np.array([5.0, 5.0, 0.2])
    order_rng = np.random.default_rng(11)
    kept = greedy_thin(pts, 0.2, order_rng)
    order = np.random.default_rng(11).permutation(len(pts))
    tree = cKDTree(pts)
    alive = np.ones(len(pts), dtype=bool)
    for i in order:  # reducePts_haa: a visited point that is still in removes its neighbours
        if alive[i]:
            alive[tree.query_ball_point(pts[i], 0.2)] = False
            alive[i] = True
    np.testing.assert_array_equal(kept, np.flatnonzero(alive))


def test_obsmask_covers_the_stl_and_the_plane_keeps_the_object_side(synth):
    root, _ = synth
    stl = read_ply(layouts.stl_path(root, SCAN)).xyz.astype(np.float64)
    m = scipy.io.loadmat(layouts.obsmask_path(root, SCAN))
    mask, bb, res = m["ObsMask"].astype(bool), m["BB"], float(m["Res"][0, 0])
    # The official lookup: 1-based voxel round((q - BB(1,:)) / Res + 1), MATLAB round = half away from 0.
    q = (stl - bb[0]) / res + 1
    vox = (np.sign(q) * np.floor(np.abs(q) + 0.5)).astype(np.int64)
    assert np.all(vox >= 1) and np.all(vox <= np.array(mask.shape))
    assert mask[vox[:, 0] - 1, vox[:, 1] - 1, vox[:, 2] - 1].all()
    np.testing.assert_allclose(bb[1], bb[0] + (np.array(mask.shape) - 1) * res)
    assert 0.01 < mask.mean() < 0.5  # a shell around the surface, not the whole box
    P = scipy.io.loadmat(layouts.plane_path(root, SCAN))["P"]
    side = np.concatenate([stl, np.ones((len(stl), 1))], 1) @ P
    assert (side[:, 0] > 0).all()
    scene = make_scene(_scene_seed(), "default")
    below = scene.to_world(np.array([[0.0, 0.0, -5.0], [30.0, -20.0, -3.0]]))
    above = scene.to_world(np.array([[0.0, 0.0, 20.0]]))
    assert (np.concatenate([below, np.ones((2, 1))], 1) @ P < 0).all()
    assert (np.concatenate([above, np.ones((1, 1))], 1) @ P > 0).all()


# ---------------------------------------------------------------------------------------------- stereo, lights
def test_stereo_disparity_warps_the_right_image_onto_the_left(synth):
    root, _ = synth
    d = layouts.stereo_dir(root, SCAN, 0)
    left = torch.as_tensor(read_image(d / "im0.png"), dtype=torch.float64).permute(2, 0, 1)[None]
    right = torch.as_tensor(read_image(d / "im1.png"), dtype=torch.float64).permute(2, 0, 1)[None]
    disp0 = _t(read_pfm(d / "disp0GT.pfm"))[None, None]
    disp1 = _t(read_pfm(d / "disp1GT.pfm"))[None, None]
    warped, valid = stereo_warp(right, disp0)
    # Non-occluded: the right disparity at the matched pixel agrees (left-right consistency).
    back, _ = stereo_warp(disp1, disp0)
    ok = valid & (disp0 > 0) & ((back - disp0).abs() < 0.5)
    assert ok.double().mean() > 0.5
    err_gt = (warped - left).abs().mean(1, keepdim=True)[ok].mean()
    zero, _ = stereo_warp(right, torch.zeros_like(disp0))
    err_zero = (zero - left).abs().mean(1, keepdim=True)[ok].mean()
    assert err_gt < 0.3 * err_zero, f"GT warp error {err_gt:.2f} vs zero-disparity {err_zero:.2f}"
    assert (disp0[disp0 > 0] > 1.0).all()


def test_the_seven_lights_differ_in_exposure(synth):
    root, _ = synth
    means = [read_image(layouts.rect_path(root, SCAN, 1, light)).mean() for light in range(NUM_LIGHTS)]
    assert max(means) > 1.3 * min(means)
    assert len({round(m, 1) for m in means}) == NUM_LIGHTS


# ---------------------------------------------------------------------------------------------- determinism, CLI
def test_same_seed_gives_byte_identical_files(synth, tmp_path):
    root, _ = synth
    generate_scan(tmp_path, SCAN, size=(W, H), num_views=V, seed=SEED, stereo=True, workers=1)
    first = sorted(p.relative_to(root) for p in Path(root).rglob("*") if p.is_file())
    second = sorted(p.relative_to(tmp_path) for p in Path(tmp_path).rglob("*") if p.is_file())
    assert first == second and len(first) > 10 * V
    for rel in first:
        assert (Path(root) / rel).read_bytes() == (tmp_path / rel).read_bytes(), f"{rel} differs"


def test_write_mat_has_a_fixed_header(tmp_path):
    data = {"P": np.arange(4.0).reshape(4, 1), "ObsMask": np.eye(3, dtype=bool)[:, :, None]}
    write_mat(tmp_path / "a.mat", data)
    write_mat(tmp_path / "b.mat", data)
    assert (tmp_path / "a.mat").read_bytes() == (tmp_path / "b.mat").read_bytes()
    back = scipy.io.loadmat(tmp_path / "a.mat")
    np.testing.assert_array_equal(back["P"], data["P"])
    np.testing.assert_array_equal(back["ObsMask"].astype(bool), data["ObsMask"])


def test_cli_writes_all_layouts_and_rejects_bad_sizes(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "o"), "--scans", "1", "--size", "32x24", "--views", "3"]) == 0
    assert find_scan(tmp_path / "o" / "scan1").view_ids == [0, 1, 2]
    assert (tmp_path / "o" / "Points" / "stl" / "stl001_total.ply").is_file()
    assert main(["synth", str(tmp_path / "p"), "--size", "30x24", "--views", "3"]) == 2
    assert "multiples of 4" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "p"), "--views", "60"]) == 2
