"""Issue 6: depth-map fusion (``mocha fuse``, ``mocha_mvs.fusion``).

The scene is analytic (a sphere in front of a plane, exact ray intersection) seen by the real DTU
scan 24 cameras of ../shared, downscaled to 80x60, with the real pair.txt restricted to five views.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mocha_core.checks import ShapeError
from mocha_core.geometry import scale_intrinsics
from mocha_mvs.cli import main
from mocha_mvs.fusion import fuse as fuse_module
from mocha_mvs.fusion import reference
from mocha_mvs.fusion.analytic_scene import render_depth, scene_for_cameras
from mocha_mvs.fusion.config import FusionConfig, levels_for
from mocha_mvs.fusion.consistency import (
    ConsistencyErrors,
    dynamic_pass,
    dynamic_strictness,
    level_pass,
    ref_pixels,
    sort_sources,
)
from mocha_mvs.fusion.cpu_path import numba_available
from mocha_mvs.fusion.fuse import (
    CUDA_CHUNK,
    CUDA_RESIDENT_BYTES,
    DEFAULT_CHUNK,
    DeviceSettings,
    device_settings,
    fuse_scan,
    upload,
)
from mocha_mvs.fusion.inputs import open_inputs
from mocha_mvs.fusion.postprocess import postprocess
from mocha_mvs.io.cams import CamFile, write_cam
from mocha_mvs.io.images import read_image, write_image
from mocha_mvs.io.pairs import ViewPairs, read_pair, write_pair
from mocha_mvs.io.pfm import read_pfm, write_pfm
from mocha_mvs.io.ply import read_ply
from mocha_mvs.io.scan import find_scan

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
QUARTER = SHARED / "data" / "dtu_scan24" / "quarter"
PAIR = SHARED / "data" / "dtu_scan24" / "pair.txt"
VIEWS = [0, 1, 9, 10, 11]  # view 0 and four of its best-ranked neighbours
SCALE = 0.2  # 400x300 -> 80x60


def _make_scan(root: Path, views=VIEWS, scale=SCALE, noise=0.002, outliers=0.08, holes=0.03, seed=0,
               confidence=True):
    """Write a scan (images, cams, pair.txt) and a depth folder of the analytic scene.

    Returns:
        (scan dir, depth dir, scene, {view: GT depth}, {view: outlier mask}).
    """
    rng = np.random.default_rng(seed)
    layout = find_scan(QUARTER, pair_path=PAIR, check_sizes=False)
    full = read_pair(PAIR)
    w, h = round(400 * scale), round(300 * scale)
    scene = scene_for_cameras([layout.camera(v).cam_T_world for v in layout.view_ids])
    scan, depths = root / "scan", root / "depths"
    gt, bad_masks = {}, {}
    for v in views:
        cam = layout.camera(v)
        K = scale_intrinsics(cam.K, w / 400, h / 300)
        write_cam(scan / "cams" / f"{v:08d}_cam.txt", CamFile(K=K, cam_T_world=cam.cam_T_world))
        image = cv2.resize(read_image(layout.images[v]), (w, h), interpolation=cv2.INTER_AREA)
        write_image(scan / "images" / f"{v:08d}.png", image)
        depth = render_depth(scene, K, cam.cam_T_world, h, w)
        gt[v] = depth
        noisy = depth * (1 + noise * rng.standard_normal(depth.shape))
        bad = rng.random(depth.shape) < outliers
        noisy[bad] *= rng.choice([0.9, 1.1], size=int(bad.sum())) * rng.uniform(0.95, 1.05, size=int(bad.sum()))
        noisy[rng.random(depth.shape) < holes] = 0.0
        bad_masks[v] = bad
        write_pfm(depths / "depth_est" / f"{v:08d}.pfm", noisy.astype(np.float32))
        if confidence:
            conf = np.clip(rng.uniform(0.2, 1.0, size=depth.shape), 0, 1)
            write_pfm(depths / "confidence" / f"{v:08d}.pfm", conf.astype(np.float32))
    sources = [[s for s in full.sources_of(v) if s in views] for v in views]
    write_pair(scan / "pair.txt", ViewPairs(refs=list(views), sources=sources))
    return scan, depths, scene, gt, bad_masks


@pytest.fixture(scope="module")
def noisy_scan(tmp_path_factory):
    root = tmp_path_factory.mktemp("fusion")
    scan, depths, scene, gt, bad = _make_scan(root)
    inputs = open_inputs(scan, depths)
    views = {}
    for v in inputs.views:
        K, T = inputs.camera(v)
        views[v] = reference.RefView(inputs.depth(v).astype(np.float64), inputs.confidence(v), K, T, inputs.image(v))
    errors = reference.all_pair_errors(views, inputs.pairs)
    return dict(scan=scan, depths=depths, scene=scene, gt=gt, bad=bad, views=views, errors=errors)


# The torch path everywhere; the numba kernels where numba is installed (CI installs it: the `fast` extra).
BACKENDS = ["torch", pytest.param("numba", marks=pytest.mark.skipif(not numba_available(),
                                                                    reason="numba is not installed"))]


def _fast(noisy_scan, config, dtype=torch.float64, backend="torch", **kw):
    inputs = open_inputs(noisy_scan["scan"], noisy_scan["depths"], num_src=config.num_src,
                         confidence="auto" if config.conf_thresh is not None else "ignore", **kw)
    return fuse_scan(inputs, config, dtype=dtype, keep_pixels=True, backend=backend)


# ---- equivalence with the numpy reference -------------------------------------------------------------

CONFIGS = {
    "normal": FusionConfig(mode="normal"),
    "dynamic": FusionConfig(mode="dynamic"),
    "igev": FusionConfig(mode="igev"),
    "dynamic-t-no-conf-3src": FusionConfig(mode="dynamic", dynamic_t=-0.2, conf_thresh=None, num_src=3),
    "normal-2px-2views": FusionConfig(mode="normal", pixel_thresh=2.0, rel_thresh=0.005, min_views=2),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", list(CONFIGS))
def test_fusion_matches_numpy_reference(noisy_scan, name, backend):
    config = CONFIGS[name]
    views = noisy_scan["views"]
    if config.conf_thresh is None:
        views = {v: reference.RefView(r.depth, None, r.K, r.cam_T_world, r.rgb) for v, r in views.items()}
    pairs = [(r, list(s)) for r, s in open_inputs(noisy_scan["scan"], noisy_scan["depths"]).pairs]
    ref = reference.fuse_reference(views, pairs, config, errors=noisy_scan["errors"])
    fast = _fast(noisy_scan, config, backend=backend)
    assert fast.t == ref["t"]
    total = 0
    for r, _ in pairs:
        mask = ref["masks"][r]
        mine = fast.pixel[fast.view == r]
        # Identical masks, not merely similar ones: same pixels in the same (row-major) order.
        np.testing.assert_array_equal(mine, np.flatnonzero(mask))
        np.testing.assert_allclose(fast.xyz[fast.view == r], ref["xyz"][r], rtol=0, atol=2e-4)  # float32 output
        np.testing.assert_array_equal(fast.rgb[fast.view == r], ref["rgb"][r])
        total += int(mask.sum())
        # The masks are not trivial: some pixels with depth are rejected, many are kept.
        assert 0.1 * mask.size < mask.sum() < (views[r].depth > 0).sum()
    assert len(fast) == total


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", ["normal", "dynamic"])
def test_float32_checks_agree_with_reference(noisy_scan, backend, mode):
    config = CONFIGS[mode]
    ref = reference.fuse_reference(noisy_scan["views"], open_inputs(noisy_scan["scan"], noisy_scan["depths"]).pairs,
                                   config, errors=noisy_scan["errors"])
    fast = _fast(noisy_scan, config, dtype=torch.float32, backend=backend)
    for r, mask in ref["masks"].items():
        mine = np.zeros(mask.size, dtype=bool)
        mine[fast.pixel[fast.view == r]] = True
        assert np.count_nonzero(mine != mask.reshape(-1)) <= 0.002 * mask.size


# ---- the fast dynamic rule equals the literal one -------------------------------------------------------

def _random_errors(seed=0, s=10, n=4000, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    dist = torch.rand(s, n, generator=g, dtype=torch.float64) * 3 * scale
    rel = torch.rand(s, n, generator=g, dtype=torch.float64) * 0.01 * scale
    valid = torch.rand(s, n, generator=g) > 0.1
    return ConsistencyErrors(dist=dist, rel=rel, depth=torch.rand(s, n, generator=g, dtype=torch.float64) + 500,
                             valid=valid)


@pytest.mark.parametrize("t", [-0.5, 0.0, 0.3])
@pytest.mark.parametrize("s", [1, 4, 10])
def test_dynamic_pass_equals_literal_levels(t, s):
    errors = _random_errors(seed=s, s=s, scale=10.0**-t)  # errors around the thresholds of this t
    config = FusionConfig(mode="dynamic", dynamic_t=t)
    lit = level_pass(errors, levels_for(config))
    fast = dynamic_pass(errors, 4.0 * 10**t, 1300.0 * 10**t)
    for a, b in zip(lit, fast):
        assert torch.equal(a, b)
    assert 0 < int(lit[0].sum()) < errors.dist.shape[1] or s == 1


def test_dynamic_strictness_predicts_every_t():
    errors = _random_errors(seed=3)
    q = dynamic_strictness(errors)
    for t in np.linspace(-1, 1, 9):
        passed = dynamic_pass(errors, 4.0 * 10**t, 1300.0 * 10**t)[0]
        assert torch.equal(q < 10.0 ** (-t), passed)


def test_sort_sources_is_a_sort():
    values = torch.rand(10, 333, generator=torch.Generator().manual_seed(1))
    values[2, :10] = float("inf")
    assert torch.equal(torch.stack(sort_sources(values)), torch.sort(values, dim=0).values)


def test_ref_pixels_checks_shapes():
    with pytest.raises(ShapeError):
        ref_pixels(torch.ones(1, 4, 5))
    with pytest.raises(ShapeError):
        ref_pixels(torch.ones(4, 5), keep=torch.ones(5, 4, dtype=torch.bool))


# ---- quality on the analytic scene ---------------------------------------------------------------------

def test_exact_depth_fuses_onto_the_surface(tmp_path):
    scan, depths, scene, gt, _ = _make_scan(tmp_path, noise=0.0, outliers=0.0, holes=0.0, confidence=False)
    result = fuse_scan(open_inputs(scan, depths), FusionConfig(mode="normal"))
    kept = len(result) / sum(d.size for d in gt.values())
    assert kept > 0.5, kept  # most pixels are seen by >= 3 of the 4 sources
    err = scene.distance(result.xyz.astype(np.float64))
    # Pixels are ~5 mm wide here. Away from silhouettes bilinear resampling of exact depth is exact to
    # ~0.01 mm; at silhouettes a source sample mixing sphere and plane can still pass 1 px / 1 %, so
    # the bound there is what the thresholds allow: the average stays within 1 % of the exact depth.
    assert np.median(err) < 0.01 and np.percentile(err, 90) < 0.1, np.percentile(err, [50, 90])
    assert err.max() < 0.01 * max(d.max() for d in gt.values())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", ["normal", "dynamic"])
def test_outliers_are_rejected(noisy_scan, mode, backend):
    result = _fast(noisy_scan, FusionConfig(mode=mode, conf_thresh=None), dtype=torch.float32, backend=backend)
    survived_bad = survived_good = n_bad = n_good = 0
    for v, bad in noisy_scan["bad"].items():
        kept = np.zeros(bad.size, dtype=bool)
        kept[result.pixel[result.view == v]] = True
        valid = noisy_scan["views"][v].depth.reshape(-1) > 0
        survived_bad += np.count_nonzero(kept & bad.reshape(-1) & valid)
        survived_good += np.count_nonzero(kept & ~bad.reshape(-1) & valid)
        n_bad += np.count_nonzero(bad.reshape(-1) & valid)
        n_good += np.count_nonzero(~bad.reshape(-1) & valid)
    # 10 % depth errors are 10x the loosest threshold: none may survive. A good pixel needs 3 of 4 clean
    # source samples, each touching 4 source pixels of which 11 % are outliers or holes: ~25 % survive.
    assert survived_bad == 0
    assert survived_good > 0.2 * n_good
    # Averaging over consistent views makes the kept points more accurate than the noisy input.
    err = noisy_scan["scene"].distance(result.xyz.astype(np.float64))
    assert np.median(err) < 0.002 * 700 / 2


# ---- the command line ----------------------------------------------------------------------------------

def test_cli_writes_skips_and_overwrites(noisy_scan, tmp_path, capsys):
    out = tmp_path / "cloud.ply"
    args = ["fuse", "--scan-dir", str(noisy_scan["scan"]), "--depth-dir", str(noisy_scan["depths"]), "--out", str(out)]
    assert main(args) == 0
    cloud = read_ply(out)
    text = capsys.readouterr().out
    assert f"{len(cloud)} points" in text
    assert cloud.rgb is not None and cloud.xyz.dtype == np.float32
    with open(out, "rb") as f:
        assert b"format binary_little_endian" in f.read(200)
    mtime = out.stat().st_mtime_ns
    assert main(args) == 0
    assert "skipped" in capsys.readouterr().out and out.stat().st_mtime_ns == mtime
    assert main([*args, "--overwrite", "--mode", "normal"]) == 0
    assert len(read_ply(out)) != len(cloud)


def test_cli_official_names_for_several_scans(noisy_scan, tmp_path):
    scans, depths = tmp_path / "scans", tmp_path / "depths"
    scans.mkdir()
    depths.mkdir()
    (scans / "scan24").symlink_to(noisy_scan["scan"], target_is_directory=True)
    (depths / "scan24").symlink_to(noisy_scan["depths"], target_is_directory=True)
    assert main(["fuse", "--scan-dir", str(scans), "--depth-dir", str(depths), "--out-dir", str(tmp_path / "out"),
                 "--scans", "24", "--method", "itermvs", "--mode", "normal"]) == 0
    assert (tmp_path / "out" / "itermvs024_l3.ply").is_file()


def test_fuse_py_wrapper_runs_mocha_fuse(noisy_scan, tmp_path):
    out = tmp_path / "w.ply"
    proc = subprocess.run([sys.executable, str(ROOT / "fuse.py"), "--scan-dir", str(noisy_scan["scan"]),
                           "--depth-dir", str(noisy_scan["depths"]), "--out", str(out), "--mode", "normal"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert len(read_ply(out)) > 1000


def test_postprocess_downsamples_and_orients_normals(noisy_scan):
    result = _fast(noisy_scan, FusionConfig(mode="normal"), dtype=torch.float32)
    centres = np.array([-v.cam_T_world[:3, :3].T @ v.cam_T_world[:3, 3] for v in noisy_scan["views"].values()])
    xyz, rgb, normals = postprocess(result.xyz, result.rgb, voxel=4.0, outlier_neighbors=8, normals=True,
                                    camera_centres=centres)
    assert 0 < len(xyz) < len(result) and rgb.shape == xyz.shape and normals.shape == xyz.shape
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    assert np.all(np.sum(normals * (centres.mean(0) - xyz), axis=1) >= 0)


# ---- bad input -----------------------------------------------------------------------------------------

def _copy_scan(noisy_scan, tmp_path):
    import shutil

    scan, depths = tmp_path / "scan", tmp_path / "depths"
    shutil.copytree(noisy_scan["scan"], scan)
    shutil.copytree(noisy_scan["depths"], depths)
    return scan, depths


def _fuse_fails(scan, depths, out, capsys, *extra):
    code = main(["fuse", "--scan-dir", str(scan), "--depth-dir", str(depths), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and not out.exists()
    return err


def _edit_depth(depths, view, edit):
    path = depths / "depth_est" / f"{view:08d}.pfm"
    depth = read_pfm(path)
    write_pfm(path, edit(depth))
    return path


@pytest.mark.parametrize("case,expect", [
    ("missing_depth", "no depth map for views [9]"),
    ("missing_confidence", "no confidence map for reference views [10]"),
    ("nan", "view 1: 1 NaN depth values"),
    ("negative", "view 11: 2 negative depth values"),
    ("other_size", "view 9: depth map is 80x59"),
    ("confidence_size", "view 0: confidence map has shape (60, 79)"),
    ("all_zero", "no point survived fusion"),
])
def test_bad_input_fails_cleanly_naming_the_view(noisy_scan, tmp_path, capsys, case, expect):
    scan, depths = _copy_scan(noisy_scan, tmp_path)
    if case == "missing_depth":
        (depths / "depth_est" / "00000009.pfm").unlink()
    elif case == "missing_confidence":
        (depths / "confidence" / "00000010.pfm").unlink()
    elif case == "nan":
        _edit_depth(depths, 1, lambda d: np.where(np.arange(d.size).reshape(d.shape) == 7, np.nan, d))
    elif case == "negative":
        _edit_depth(depths, 11, lambda d: np.where(np.arange(d.size).reshape(d.shape) < 2, -1.0, d))
    elif case == "other_size":
        _edit_depth(depths, 9, lambda d: d[:-1])
    elif case == "confidence_size":
        write_pfm(depths / "confidence" / "00000000.pfm", np.ones((60, 79), np.float32))
    elif case == "all_zero":
        for v in VIEWS:
            _edit_depth(depths, v, np.zeros_like)
    err = _fuse_fails(scan, depths, tmp_path / "out.ply", capsys)
    assert expect in err, err


def test_depth_maps_of_another_size_than_the_images(noisy_scan, tmp_path, capsys):
    scan, depths = _copy_scan(noisy_scan, tmp_path)
    for v in VIEWS:  # IGEV-MVS style: depth at 80x56 for 80x60 images
        _edit_depth(depths, v, lambda d: cv2.resize(d, (80, 56), interpolation=cv2.INTER_NEAREST))
        write_pfm(depths / "confidence" / f"{v:08d}.pfm", np.ones((56, 80), np.float32))
    err = _fuse_fails(scan, depths, tmp_path / "out.ply", capsys)
    assert "depth map is 80x56 but its image 00000000.png is 80x60" in err and "--rescale-cams" in err
    assert main(["fuse", "--scan-dir", str(scan), "--depth-dir", str(depths), "--out", str(tmp_path / "ok.ply"),
                 "--rescale-cams", "mvsnet", "--mode", "normal"]) == 0
    assert len(read_ply(tmp_path / "ok.ply")) > 500


def test_cameras_written_beside_the_depth_maps_are_used(noisy_scan, tmp_path):
    scan, depths = _copy_scan(noisy_scan, tmp_path)
    for v in VIEWS:  # what `mocha mvs --image-size 80x56` leaves: depth, confidence and cams at 80x56
        _edit_depth(depths, v, lambda d: cv2.resize(d, (80, 56), interpolation=cv2.INTER_NEAREST))
        write_pfm(depths / "confidence" / f"{v:08d}.pfm", np.ones((56, 80), np.float32))
        cam = find_scan(scan).camera(v)
        write_cam(depths / "cams" / f"{v:08d}_cam.txt",
                  CamFile(K=scale_intrinsics(cam.K, 1.0, 56 / 60), cam_T_world=cam.cam_T_world))
    assert main(["fuse", "--scan-dir", str(scan), "--depth-dir", str(depths), "--out", str(tmp_path / "ok.ply"),
                 "--mode", "normal"]) == 0
    cloud = read_ply(tmp_path / "ok.ply")
    assert len(cloud) > 500
    assert np.median(noisy_scan["scene"].distance(cloud.xyz.astype(np.float64))) < 1.0


def test_interrupted_write_leaves_no_ply(noisy_scan, tmp_path, monkeypatch):
    import contextlib

    from mocha_mvs.io import ply as ply_module

    real_open = ply_module.atomic_open

    class HeaderThenInterrupt:
        def __init__(self, f):
            self.f, self.calls = f, 0

        def write(self, data):
            self.calls += 1
            if self.calls > 1:  # the header is written, then a Ctrl-C (or a kill) arrives mid-file
                self.f.write(bytes(data)[:100])
                raise KeyboardInterrupt
            return self.f.write(data)

    @contextlib.contextmanager
    def interrupted_open(path, mode="wb"):
        with real_open(path, mode) as f:
            yield HeaderThenInterrupt(f)

    monkeypatch.setattr(ply_module, "atomic_open", interrupted_open)
    out = tmp_path / "out" / "cloud.ply"
    code = main(["fuse", "--scan-dir", str(noisy_scan["scan"]), "--depth-dir", str(noisy_scan["depths"]),
                 "--out", str(out), "--mode", "normal"])
    assert code == 130
    assert not out.exists() and list(out.parent.iterdir()) == []


# ---- devices: the CUDA settings, run on the CPU -----------------------------------------------------------

def test_device_settings_are_chosen_by_device_type(monkeypatch):
    from mocha_mvs.device import resolve_device

    assert device_settings("cpu") == DeviceSettings(chunk=DEFAULT_CHUNK, resident_bytes=0, pin=False)
    cuda = DeviceSettings(chunk=CUDA_CHUNK, resident_bytes=CUDA_RESIDENT_BYTES, pin=True)
    assert device_settings(torch.device("cuda", 1)) == cuda  # a torch.device needs no GPU
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert device_settings(resolve_device("auto")) == cuda
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert device_settings(resolve_device("auto")).chunk == DEFAULT_CHUNK


def _counted_fusion(noisy_scan, monkeypatch, config, **kw):
    """fuse_scan on the CPU with ``kw``, and the views whose depth was uploaded, in order."""
    inputs = open_inputs(noisy_scan["scan"], noisy_scan["depths"])
    read = inputs.depth
    uploads = []
    monkeypatch.setattr(inputs, "depth", lambda v: uploads.append(v) or read(v))
    return fuse_scan(inputs, config, device="cpu", keep_pixels=True, backend="torch", **kw), uploads, inputs.pairs


def _same_cloud(a, b):
    np.testing.assert_array_equal(a.pixel, b.pixel)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert a.stats == b.stats and a.t == b.t


@pytest.mark.parametrize("mode", ["dynamic", "igev"])
def test_cuda_settings_on_the_cpu_give_the_cpu_cloud_bit_for_bit(noisy_scan, monkeypatch, mode):
    config = FusionConfig(mode=mode)
    cpu, cpu_uploads, pairs = _counted_fusion(noisy_scan, monkeypatch, config)
    passes = 2 if mode == "igev" else 1  # igev checks every view once for its t, then fuses
    assert len(cpu_uploads) == passes * sum(1 + len(s) for _, s in pairs)  # CPU: no resident copies
    cuda, cuda_uploads, _ = _counted_fusion(noisy_scan, monkeypatch, config, chunk=CUDA_CHUNK,
                                            resident_bytes=CUDA_RESIDENT_BYTES, pin=False)
    _same_cloud(cuda, cpu)
    # Resident across reference views: each depth map goes to the device once per scan.
    assert sorted(cuda_uploads) == sorted({v for r, s in pairs for v in [r, *s]})
    # Chunks that split the 80x60 views (~4000 checked pixels each) into 2 and ~30 parts give the same
    # points, bit for bit: sums over sources run in one order, and no part is narrow enough for torch's
    # small-matmul kernel (fuse._chunks).
    assert min(s.after_confidence for s in cpu.stats) > 2048
    for chunk in (2048, 134) if mode == "dynamic" else ():  # igev's passes run the same chunks
        split, _, _ = _counted_fusion(noisy_scan, monkeypatch, config, chunk=chunk)
        _same_cloud(split, cpu)


def test_pinned_uploads_run_on_the_cpu(noisy_scan, monkeypatch):
    pinned = []

    def fake_pin(self):  # Tensor.pin_memory needs a GPU; the path around it is what is tested
        pinned.append(self.shape)
        return self.clone()

    config = FusionConfig(mode="dynamic")
    cpu, _, _ = _counted_fusion(noisy_scan, monkeypatch, config)
    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    result, uploads, pairs = _counted_fusion(noisy_scan, monkeypatch, config, resident_bytes=CUDA_RESIDENT_BYTES,
                                             pin=True)
    _same_cloud(result, cpu)
    assert len(pinned) == len(uploads) + len(pairs)  # every depth map once, every confidence map once


def test_upload_converts_on_the_device_and_copies_nothing_it_need_not():
    array = np.arange(6, dtype=np.float32).reshape(2, 3) + 0.1
    same = upload(array, torch.device("cpu"), torch.float32, pin=False)
    assert same.data_ptr() == array.ctypes.data  # float32 on the CPU: the host cache's own memory
    wide = upload(array, torch.device("cpu"), torch.float64, pin=False)
    assert wide.dtype == torch.float64 and torch.equal(wide, torch.from_numpy(array.astype(np.float64)))


def test_resident_depth_maps_are_a_byte_bounded_lru(noisy_scan, monkeypatch):
    inputs = open_inputs(noisy_scan["scan"], noisy_scan["depths"])
    one_map = inputs.size[0] * inputs.size[1] * 8  # float64
    views = fuse_module._Views(inputs, torch.device("cpu"), torch.float64, resident_bytes=2 * one_map, pin=False)
    read = inputs.depth
    reads = []
    monkeypatch.setattr(inputs, "depth", lambda v: reads.append(v) or read(v))
    for v in (0, 1, 9, 1, 0):
        depth = views.depth(v)
        np.testing.assert_array_equal(depth.numpy(), read(v))
    # 9 pushed 0 out; 1 stayed (used again), then 0 came back and pushed 9 out.
    assert reads == [0, 1, 9, 0] and views.resident_views() == [1, 0]
    tiny = fuse_module._Views(inputs, torch.device("cpu"), torch.float64, resident_bytes=one_map - 1, pin=False)
    tiny.depth(0)
    assert tiny.resident_views() == []  # a map over the budget is used, not kept


def test_cli_precision_selects_nothing_and_device_cuda_is_refused(noisy_scan, tmp_path, capsys, monkeypatch):
    base = ["fuse", "--scan-dir", str(noisy_scan["scan"]), "--depth-dir", str(noisy_scan["depths"]), "--device", "cpu"]
    assert main([*base, "--out", str(tmp_path / "fp32.ply")]) == 0
    assert "on cpu" in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "bf16.ply"), "--precision", "bf16"]) == 0
    assert "--precision bf16: fusion's checks are geometry and run in float32" in capsys.readouterr().out
    a, b = read_ply(tmp_path / "fp32.ply"), read_ply(tmp_path / "bf16.ply")
    np.testing.assert_array_equal(a.xyz, b.xyz)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main([*base[:-1], "cuda", "--out", str(tmp_path / "cuda.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--device cuda: torch sees no CUDA GPU" in err
    assert not (tmp_path / "cuda.ply").exists()


# ---- quality with the DTU evaluator on a `mocha synth` scan ---------------------------------------------

def test_fused_cloud_scores_better_than_raw_depth_maps(tmp_path):
    from mocha_mvs.data.synthetic import generate_scan, layouts
    from mocha_mvs.evaluation.dtu import evaluate_scan, load_dtu_ground_truth

    generate_scan(tmp_path, 1, size=(160, 120), num_views=12, seed=0, workers=1)
    scan = layouts.test_scan_dir(tmp_path, 1)
    layout = find_scan(scan)
    rng = np.random.default_rng(0)
    raw = []
    for v in layout.view_ids:
        gt = read_pfm(layouts.depth_raw_path(tmp_path, 1, v))
        depth = gt * (1 + 0.002 * rng.standard_normal(gt.shape)).astype(np.float32)
        # 10 % outliers 1-2 % off (6-18 mm at DTU depths): wrong but within the evaluator's 20 mm
        # cut-off, the errors that hurt accuracy (farther ones are simply not counted).
        bad = (rng.random(gt.shape) < 0.1) & (gt > 0)
        sign = rng.choice([-1.0, 1.0], size=int(bad.sum()))
        depth[bad] *= (1 + sign * rng.uniform(0.01, 0.02, size=int(bad.sum()))).astype(np.float32)
        write_pfm(tmp_path / "depths" / "depth_est" / f"{v:08d}.pfm", depth)
        cam = layout.camera(v)
        ys, xs = np.nonzero(depth > 0)
        rays = np.linalg.solve(cam.K, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64))
        world_T_cam = np.linalg.inv(cam.cam_T_world)
        raw.append((world_T_cam[:3, :3] @ (rays * depth[ys, xs]) + world_T_cam[:3, 3:]).T)
    gt = load_dtu_ground_truth(tmp_path, 1)
    unfiltered = evaluate_scan(np.concatenate(raw).astype(np.float32), gt)
    fused = fuse_scan(open_inputs(scan, tmp_path / "depths"), FusionConfig(mode="dynamic"))
    scored = evaluate_scan(fused.xyz, gt)
    assert scored.acc < 0.7 * unfiltered.acc, (scored.acc, unfiltered.acc)
    assert scored.overall < unfiltered.overall, (scored.overall, unfiltered.overall)
