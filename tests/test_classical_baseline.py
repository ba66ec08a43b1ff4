"""tools/classical_baseline.py: the ZNCC plane sweep and the SGBM scoring on scenes with known answers."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mocha_core.geometry import inverse_depth_hypotheses, plane_sweep_warp

TOOL = Path(__file__).resolve().parents[1] / "tools" / "classical_baseline.py"


@pytest.fixture(scope="module")
def cb():
    spec = importlib.util.spec_from_file_location("classical_baseline", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _texture(h: int, w: int, seed: int, sigma: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((h, w)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), sigma)
    return (tex - tex.min()) / (tex.max() - tex.min())


def _translation(x: float) -> torch.Tensor:
    T = torch.eye(4)
    T[0, 3] = x
    return T


def test_zncc_sweep_recovers_a_fronto_parallel_plane(cb):
    h, w, f = 48, 64, 60.0
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    depths = inverse_depth_hypotheses(torch.tensor([400.0]), torch.tensor([800.0]), 16)[0]
    # f * baseline = 6000 puts the planes at disparities 7.5, 8.0, ..., 15.0 px, so the true plane
    # (index 9, 12 px) renders an exact integer shift and its neighbours lie half a pixel away.
    k_true, baseline = 9, 6000.0 / f
    z = depths[k_true]
    ref = torch.from_numpy(_texture(h, w, seed=0))
    srcs, poses = [], []
    for cx in (baseline, -baseline):  # a source on either side, so the average over sources is exercised
        src_T_ref = _translation(-cx)  # source centre at (cx, 0, 0) in reference coordinates
        # The plane is also fronto-parallel at depth z in the (translated) source camera: render the
        # source by warping the reference onto it at that one plane.
        src = plane_sweep_warp(ref[None, None], K[None], K[None], torch.linalg.inv(src_T_ref)[None],
                               z.reshape(1, 1))[0, 0, 0]
        srcs.append(src)
        poses.append(src_T_ref)
    assert abs(float(f * baseline / z) - 12.0) < 1e-4
    scores = cb.zncc_plane_sweep(ref, srcs, K, [K, K], poses, depths, window=5, chunk=5)
    assert scores.shape == (16, h, w)
    assert float(scores.min()) >= -1.0 - 1e-4 and float(scores.max()) <= 1.0 + 1e-4
    pred = cb.wta_depth(scores, depths)
    # Interior: the window (2 px) and the largest disparity (15 px) inside both sources.
    interior = pred[2:-2, 17:-17]
    share = float((interior == z).float().mean())
    assert share > 0.9, share
    # The true plane matches exactly: its ZNCC is ~1 where both sources see the whole window.
    assert float(scores[k_true, 2:-2, 17:-17].median()) > 0.99


def test_oracle_depth_is_the_nearest_plane(cb):
    planes = np.array([800.0, 600.0, 500.0, 400.0])
    gt = np.array([[0.0, 420.0, 460.0, 549.0], [551.0, 790.0, 900.0, 350.0]])
    expected = np.array([[400.0, 400.0, 500.0, 500.0], [600.0, 800.0, 800.0, 400.0]])
    np.testing.assert_array_equal(cb.oracle_depth(gt, planes), expected)


def test_sgbm_recovers_a_constant_shift(cb):
    h, w, d = 64, 96, 7
    tex = (255 * _texture(h, w + d, seed=1, sigma=1.2)).astype(np.uint8)
    left = np.repeat(tex[:, :w, None], 3, axis=2)
    right = np.repeat(tex[:, d:, None], 3, axis=2)  # right[x - d] = tex[x] = left[x]
    gt = np.full((h, w), float(d))
    interior = np.zeros((h, w), bool)
    interior[4:-4, 16 + 4:-4] = True  # SGBM leaves the first num_disparities columns empty
    metrics, raw, filled = cb.sgbm_pair(left, right, gt, interior)
    assert metrics["max_disp"] == 16
    assert metrics["epe"] < 0.5, metrics
    assert metrics["density"] > 90.0, metrics
    assert np.all(np.isfinite(filled))


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from mocha_mvs.data.synthetic import generate_scan

    root = tmp_path_factory.mktemp("cb_synth")
    generate_scan(root, 1, size=(96, 64), num_views=4, seed=3, stereo=True, workers=1)
    return root


def test_mvs_end_to_end_on_a_synthetic_scan(cb, synth_root, tmp_path, capsys):
    out = tmp_path / "mvs.json"
    assert cb.main(["mvs", str(synth_root), "--scans", "1", "--views", "3", "--num-depths", "16",
                    "--max-refs", "2", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "**pooled**" in printed and printed.count("\n| 1 | ") == 2
    result = json.loads(out.read_text())
    assert len(result["rows"]) == 2 and all(len(r["sources"]) == 2 for r in result["rows"])
    blocks = [*result["rows"], result["pooled"]]
    for m in (b[k] for b in blocks for k in ("wta", "oracle", "wta_textured")):
        assert m["n_pixels"] > 0
        for key in ("abs_err_mm", "median_err_mm", "pct_2mm", "pct_4mm"):
            assert math.isfinite(m[key]), (key, m)
    # The nearest plane is the best these planes allow, pixel by pixel, so every summary is at least as good.
    for block in blocks:
        assert 0.0 <= block["flat_pct"] < 100.0
        wta, oracle = block["wta"], block["oracle"]
        assert oracle["abs_err_mm"] <= wta["abs_err_mm"] + 1e-9
        assert oracle["median_err_mm"] <= wta["median_err_mm"] + 1e-9
        assert oracle["pct_2mm"] >= wta["pct_2mm"] - 1e-9
        assert oracle["pct_4mm"] >= wta["pct_4mm"] - 1e-9
    # Better than chance on textured synthetic data: a random plane is off by ~1/3 of the range.
    assert result["pooled"]["wta"]["median_err_mm"] < 0.1 * (result["rows"][0]["depth_max"]
                                                             - result["rows"][0]["depth_min"])


def test_stereo_end_to_end_on_a_synthetic_scan(cb, synth_root, capsys):
    result = cb.run_stereo(synth_root, scans=[1])
    assert len(result["rows"]) == 4 and "**pooled**" in capsys.readouterr().out
    pooled = result["pooled"]
    assert all(math.isfinite(pooled[k]) for k in ("epe", "bad_1.0", "bad_2.0", "bad_3.0", "density"))
    assert pooled["n_valid"] == sum(r["n_valid"] for r in result["rows"])
    assert all(r["max_disp"] % 16 == 0 and r["max_disp"] > r["gt_max"] for r in result["rows"])
    # What StereoSGBM reaches on these four 96x64 pairs (measured 2026-12-21: pooled EPE 0.255 px, bad-2
    # 0.39 %, density 78.0 %; per pair EPE 0.20-0.37 px, density 64-82 %), with a stated margin: twice the
    # measured error (bad-2 five times: it counts ~90 of 23,600 pixels, so a few pixels move it), density 13
    # points lower. SGBM runs in integers, so other CPUs should agree closely; the margin is for OpenCV versions.
    assert pooled["epe"] <= 0.5, pooled
    assert pooled["bad_2.0"] <= 2.0, pooled
    assert pooled["density"] >= 65.0, pooled
    assert all(r["epe"] <= 0.75 for r in result["rows"]), result["rows"]
