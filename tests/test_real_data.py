"""Issue 9: the bundled models on real data, in CI.

* MVS: ``mocha mvs`` and ``mocha fuse`` with ``mvs-tiny-synth`` on the real DTU scan 24 sample
  (quarter resolution, four neighbouring reference views), and the share of fused points that project
  inside the object masks of the 45 views that took no part in the reconstruction, and issue 27's
  speckle share (points outside more than 10 % of those masks).
* Stereo: ``stereo-tiny-synth`` on the four Middlebury v2 pairs, bad-2 per pair beside StereoSGBM.

The mask-share floor is docs/TRAINING.md's target for this setup; the speckle and bad-2 ceilings are what the
committed weights reach (measured, see docs/TRAINING.md) with a small margin: they guard against
regressions of the pipeline, not a claim of quality.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.cli import main
from mocha_mvs.io.cams import read_cam
from mocha_mvs.io.images import read_mask
from mocha_mvs.io.pairs import ViewPairs, read_pair, write_pair
from mocha_mvs.io.ply import read_ply

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DTU = SHARED / "data" / "dtu_scan24"
MIDDLEBURY = SHARED / "data" / "middlebury_v2_4pairs"
# View 0 and its three best neighbours in pair.txt: each one's best sources are mostly the others.
# Fusion reads the cameras mocha mvs wrote at the depth maps' 384x288 (DEPTHS/cams).
VIEWS = [0, 1, 9, 10]

# docs/TRAINING.md's target for this setup, as claimed (>= 85 %), not a floor below it. Measured 85.6 %
# (2026-12-17, the committed weights; old model 63.4 %, a plane 48.3 %): the margin is only 0.6 points
# (~800 of 138,335 points), which float rounding on another CPU moves by far less; a miss is a missed target.
MASK_SHARE_FLOOR = 85.0
# Issue 27's speckle share (points outside the masks of > 10 % of the other views that see them):
# a regression guard, not the target. The target is <= 2 %, missed today: measured 12.67 %
# (2026-12-21, the committed weights, Zen 1 VM; 85.65 % inside all, 138,337 points); the ceiling
# leaves 1.3 points (~1,800 points) for another CPU's rounding or a harmless pipeline change.
SPECKLE_CEILING = 14.0
# bad-2 (%) the committed stereo weights reach per pair, plus a margin; StereoSGBM is printed beside.
# Measured 2026-12-17 (the committed weights): cones 17.8, teddy 22.7, tsukuba 7.1, venus 5.0 (StereoSGBM
# 11.2, 14.3, 4.0, 1.3); the model of 2026-12-13 reached 44.1, 74.3, 95.5, 96.1.
BAD2_CEILING = {"tsukuba": 9.0, "venus": 7.0, "teddy": 25.0, "cones": 20.0}


@pytest.fixture(scope="module")
def dtu_run(tmp_path_factory):
    """A four-view copy of the quarter-resolution scan, its depth maps and the fused cloud."""
    root = tmp_path_factory.mktemp("dtu24")
    scan = root / "scan24"
    (scan / "images").mkdir(parents=True)
    (scan / "cams").mkdir()
    for v in VIEWS:
        shutil.copy(DTU / "quarter" / "images" / f"{v:08d}.png", scan / "images")
        shutil.copy(DTU / "quarter" / "cams" / f"{v:08d}_cam.txt", scan / "cams")
    full = read_pair(DTU / "pair.txt")
    sources = [[s for s in full.sources_of(r) if s in VIEWS] for r in VIEWS]
    write_pair(scan / "pair.txt", ViewPairs(refs=list(VIEWS), sources=sources,
                                           scores=[[1.0] * len(s) for s in sources]))
    depth = root / "depth"
    # 400x300 is not a multiple of 32: the model runs at 384x288 and fusion rescales the cameras.
    assert main(["mvs", "--weights", "mvs-tiny-synth", "--scan-dir", str(scan), "--out", str(depth),
                 "--views", "4", "--max-size", "400", "--threads", "2", "--no-progress"]) == 0
    ply = root / "fused.ply"
    # Four views leave each reference at most three sources, too few for the dynamic levels; and the
    # tiny model's confidence is not calibrated on real images (median ~0.17), so the check is purely
    # geometric: 1 px and 1 % depth agreement with at least 2 sources.
    assert main(["fuse", "--scan-dir", str(scan), "--depth-dir", str(depth), "--out", str(ply), "--mode", "normal",
                 "--min-views", "2", "--no-confidence", "--threads", "2", "--quiet"]) == 0
    return scan, depth, ply


def test_dtu_scan24_depth_maps_are_written_and_inside_the_depth_range(dtu_run):
    from mocha_mvs.io.pfm import read_pfm

    _, depth, _ = dtu_run
    for v in VIEWS:
        d = read_pfm(depth / "depth_est" / f"{v:08d}.pfm")
        cam = read_cam(depth / "cams" / f"{v:08d}_cam.txt")
        assert d.shape == (288, 384)
        lo, hi = cam.depth_range()
        valid = d > 0
        assert valid.mean() > 0.99
        assert d[valid].min() >= lo - 1e-3 and d[valid].max() <= hi + 1e-3


def test_dtu_scan24_fused_points_project_inside_the_other_views_masks(dtu_run):
    from mocha_mvs.demo import mask_share
    from mocha_mvs.evaluation.mask_quality import mask_quality

    _, _, ply = dtu_run
    xyz = read_ply(ply).xyz
    others = [v for v in range(49) if v not in VIEWS]
    cams = [read_cam(DTU / "quarter" / "cams" / f"{v:08d}_cam.txt") for v in others]
    masks = [read_mask(DTU / "quarter" / "masks" / f"{v:08d}.png") for v in others]
    share = mask_share(xyz, cams, masks)
    quality = mask_quality(xyz, cams, masks)
    # Context for the figure: a fronto-parallel plane at the median fused depth of view 0, every pixel.
    cam0 = read_cam(DTU / "quarter" / "cams" / f"{VIEWS[0]:08d}_cam.txt")
    z = float(np.median((xyz @ cam0.cam_T_world[:3, :3].T + cam0.cam_T_world[:3, 3])[:, 2]))
    plane = _plane_points(cam0, z, 300, 400)
    base = mask_share(plane, cams, masks)
    print(f"\nDTU scan24 (quarter, views {VIEWS}, mvs-tiny-synth): {len(xyz)} fused points; "
          f"{share['points_inside_all']:.1f} % inside the masks of all {len(others)} other views that see them, "
          f"{share['projections_inside']:.1f} % of projections inside (a plane at {z:.0f} mm through view "
          f"{VIEWS[0]}: {base['points_inside_all']:.1f} %, {base['projections_inside']:.1f} %); issue 27 measure: "
          f"{quality['inside_all']:.2f} % inside all, {quality['speckle']:.2f} % speckle (outside > 10 % of the "
          f"seeing views' masks), {quality['n_points']} points, {quality['n_unseen']} unseen")
    assert len(xyz) > 1000
    assert share["points_seen"] == len(xyz)
    assert share["points_inside_all"] >= MASK_SHARE_FLOOR
    # The numpy measure sees and counts exactly as mask_share does.
    assert quality["n_points"] == len(xyz)
    assert quality["n_unseen"] == len(xyz) - share["points_seen"]
    assert quality["inside_all"] == pytest.approx(share["points_inside_all"], abs=0.01)
    assert quality["inside_all"] >= MASK_SHARE_FLOOR
    assert quality["speckle"] <= SPECKLE_CEILING


def _plane_points(cam, z: float, height: int, width: int) -> np.ndarray:
    """World points of every 4th pixel of ``cam`` at camera depth ``z`` (N x 3)."""
    import torch

    from mocha_core.geometry import backproject, invert_pose, transform_points

    d = torch.full((1, 1, height, width), z, dtype=torch.float64)
    p = backproject(d, torch.as_tensor(cam.K)[None]).reshape(1, 3, -1)[:, :, ::4]
    return transform_points(invert_pose(torch.as_tensor(cam.cam_T_world)[None]), p)[0].T.numpy()


def test_middlebury_v2_bad2_per_pair_beside_stereosgbm():
    import torch

    from mocha_mvs.api import load_model
    from mocha_mvs.data.stereo_datasets import StereoDataset
    from mocha_mvs.demo import fill_holes, sgbm_disparity
    from mocha_mvs.evaluation.metrics import stereo_metrics

    torch.set_num_threads(2)
    model = load_model("stereo-tiny-synth", expect_head="mocha_stereo")
    ds = StereoDataset("middlebury_v2", MIDDLEBURY)
    rows = []
    for i in range(len(ds)):
        name = Path(ds.samples[i][0]).parent.name
        item = ds[i]
        with torch.inference_mode():
            pred = model(item["left"][None], item["right"][None]).estimate[0, 0].numpy()
        gt, valid = item["disp"][0].numpy(), item["valid"][0].numpy()
        left = item["left"].permute(1, 2, 0).numpy().astype(np.uint8)
        right = item["right"].permute(1, 2, 0).numpy().astype(np.uint8)
        sgbm = fill_holes(sgbm_disparity(left, right, max_disp=int(gt[valid].max()) + 8))
        m, s = stereo_metrics(pred, gt, valid), stereo_metrics(sgbm, gt, valid)
        rows.append((name, m["bad_2.0"], s["bad_2.0"], m["epe"], s["epe"]))
    print("\npair      stereo-tiny-synth bad-2  StereoSGBM bad-2   (EPE px)")
    for name, mb, sb, me, se in rows:
        print(f"{name:9s} {mb:8.1f} %            {sb:8.1f} %         ({me:.2f} vs {se:.2f})")
    assert sorted(r[0] for r in rows) == sorted(BAD2_CEILING)
    for name, mb, sb, _, _ in rows:
        assert np.isfinite(mb) and np.isfinite(sb)
        assert mb <= BAD2_CEILING[name], name
