"""Issue 15: ``mocha sfm`` (pycolmap) on the real DTU scan 24 images, and its behaviour without pycolmap.

The real-image tests run where pycolmap is installed (``pip install -e '.[dev,sfm]'``) and are skipped
elsewhere: structure from motion on the 49 quarter-resolution images (one run for the module, one
shared camera), compared with the DTU cameras after a similarity alignment. ``MOCHA_SFM_TEST_VIEWS=0,1,9,10`` runs
them on a subset of the views instead (development on a busy machine; the thresholds are the same
fractions).
"""

from __future__ import annotations

import math
import os
import shutil
import sys

import dtu_hull as dh
import numpy as np
import pytest

from mocha_mvs.cli import main
from mocha_mvs.custom.sfm import SFM_CAMERA_MODELS, run_sfm, sfm_paths
from mocha_mvs.errors import MochaInputError
from mocha_mvs.evaluation.alignment import apply_similarity_to_cam_T_world, rig_errors, umeyama
from mocha_mvs.io.cams import read_cam
from mocha_mvs.io.colmap import quaternion_from_rotation, rotation_from_quaternion
from mocha_mvs.io.scan import find_scan

pytestmark = pytest.mark.skipif(not dh.DTU.is_dir(), reason="../shared/data/dtu_scan24 is not present")

_env_views = os.environ.get("MOCHA_SFM_TEST_VIEWS")
SFM_VIEWS = [int(v) for v in _env_views.split(",")] if _env_views else list(range(49))


# ---------------------------------------------------------------------------------------------- without pycolmap
def test_without_pycolmap_sfm_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap now raises ImportError
    assert main(["sfm", dh.photos(tmp_path, [0, 1, 2]), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pycolmap" in err and "pip install -e '.[sfm]'" in err
    assert not os.path.exists(sfm_paths(tmp_path / "out")["scan"])


def test_finished_stages_are_skipped_without_pycolmap(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    out = tmp_path / "out"
    dh.sfm_outputs(out, [0, 1, 2, 9, 10])
    res = run_sfm(dh.photos(tmp_path, [0, 1, 2, 9, 10]), out, say=lambda msg: None)
    assert res.skipped_stages == ["features", "matching", "mapping", "undistortion", "import"]
    assert res.seconds == {} and res.num_registered == 5 and "every stage was done already" in res.summary()


def test_sfm_refuses_bad_inputs(tmp_path):
    with pytest.raises(MochaInputError, match="found 1 images"):
        run_sfm(dh.photos(tmp_path, [0]), tmp_path / "out")
    with pytest.raises(MochaInputError, match="--camera-model 'FOV'"):
        run_sfm(str(tmp_path / "photos"), tmp_path / "out", camera_model="FOV")
    with pytest.raises(MochaInputError, match="image folder not found"):
        run_sfm(str(tmp_path / "none"), tmp_path / "out")


def test_the_command_offers_the_library_camera_models():
    from mocha_mvs.commands import sfm as command

    assert command._CAMERA_MODELS == SFM_CAMERA_MODELS


def test_umeyama_recovers_a_similarity_and_rig_errors_are_zero_for_it():
    rng = np.random.default_rng(3)
    ref = []
    for v in range(0, 49, 4):
        T = read_cam(dh.QUARTER / "cams" / f"{v:08d}_cam.txt").cam_T_world.copy()
        # DTU's rotations are orthonormal to ~1e-6 only; exact ones keep the expected errors at float precision.
        T[:3, :3] = rotation_from_quaternion(quaternion_from_rotation(T[:3, :3]))
        ref.append(T)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    R = rotation_from_quaternion(q)
    s, t = 0.013, rng.normal(size=3)
    # A rig in another frame and unit: X_other = s R X_dtu + t.
    est = np.array([apply_similarity_to_cam_T_world(T, s, R, t) for T in ref])
    err = rig_errors(est, np.array(ref))
    # The bounds from float64's rounding (eps 2.2e-16), not from a run: the centres (|c| <= 650 mm) carry
    # ~eps |c| = 1.4e-13 mm each, and Umeyama's rotation moves by that over the rig's smallest spread
    # (80 mm): ~1.8e-15 rad = 1e-13 degrees, ~1.5e-13 mm at the cameras. Bounds of 100x that hold on
    # any CPU's order of summation (measured: 6e-15 degrees, 1.2e-13 mm). With arccos alone the angle
    # had a floor of sqrt(2 eps) = 1.2e-6 degrees (mocha_mvs.evaluation.alignment.rotation_angle).
    assert err.scale == pytest.approx(1 / s, rel=1e-13)
    assert err.rotation_deg.max() < 1e-11 and err.centre.max() < 1e-11
    assert 500 < err.rig_radius < 800  # mm: the DTU cameras sit ~0.6 m from the object
    c = -np.einsum("vji,vj->vi", est[:, :3, :3], est[:, :3, 3])
    c_ref = -np.einsum("vji,vj->vi", np.array(ref)[:, :3, :3], np.array(ref)[:, :3, 3])
    s2, R2, t2 = umeyama(c_ref, c)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)


# ---------------------------------------------------------------------------------------------- with pycolmap
@pytest.fixture(scope="module")
def sfm_run(tmp_path_factory):
    pytest.importorskip("pycolmap")
    root = tmp_path_factory.mktemp("sfm")
    photos = root / "photos"
    photos.mkdir()
    for v in SFM_VIEWS:
        shutil.copy(dh.QUARTER / "images" / f"{v:08d}.png", photos / f"{v:08d}.png")
    # DTU's 49 images come from one camera: --single-camera, as docs/CUSTOM_DATA.md advises for such
    # photos (on 8 of the views it brought the median rotation error from ~3.5 to ~0.4 degrees).
    res = run_sfm(photos, root / "out", single_camera=True, say=lambda msg: None)
    scan = find_scan(root / "out" / "scan")
    with open(root / "out" / "scan" / "views.txt") as f:
        names = [ln.split()[3] for ln in f if not ln.startswith("#")]
    dtu_views = [int(os.path.splitext(n)[0]) for n in names]
    return res, scan, dtu_views


def test_sfm_registers_the_views(sfm_run):
    res, scan, dtu_views = sfm_run
    need = math.ceil(45 / 49 * len(SFM_VIEWS))
    assert res.num_registered >= need, res.summary()
    assert len(scan.view_ids) >= need and sorted(dtu_views) == sorted(set(dtu_views))
    assert set(res.seconds) == {"features", "matching", "mapping", "undistortion", "import"}


def test_sfm_cameras_match_the_dtu_cameras_after_a_similarity(sfm_run):
    _, scan, dtu_views = sfm_run
    est = np.array([scan.camera(v).cam_T_world for v in scan.view_ids])
    ref = np.array([dh.cams()[d].cam_T_world for d in dtu_views])
    err = rig_errors(est, ref)
    assert err.median_rotation_deg <= 1.0, err.median_rotation_deg
    assert err.median_centre_relative <= 0.01, (err.median_centre, err.rig_radius)


def test_sfm_depth_ranges_contain_the_visual_hull(sfm_run):
    # The object's depth at its pixels, measured in the DTU cameras (mm), must lie inside the scan's
    # range once converted to the SfM unit by the similarity's scale.
    _, scan, dtu_views = sfm_run
    est = np.array([scan.camera(v).cam_T_world for v in scan.view_ids])
    ref = np.array([dh.cams()[d].cam_T_world for d in dtu_views])
    scale = rig_errors(est, ref).scale  # mm per SfM unit
    inside = total = 0
    for v, d in list(zip(scan.view_ids, dtu_views, strict=True))[::3]:
        lo, hi = scan.camera(v).depth_range()
        ys, xs = np.nonzero(dh.masks()[d][::3, ::3])
        z = dh.front_depth(dh.cams()[d], xs * 3.0, ys * 3.0, *dh.sphere_depths(dh.cams()[d]))
        z = z[z > 0] / scale
        inside += int(np.count_nonzero((z >= lo) & (z <= hi)))
        total += z.size
    assert total > 1000 and inside / total >= 0.99, f"{inside / total:.2%} of the object's pixels inside the range"


def test_sfm_scan_passes_mocha_check(sfm_run, capsys):
    _, scan, _ = sfm_run
    assert main(["check", scan.root]) == 0
    assert "min_interval_num_max" in capsys.readouterr().out
