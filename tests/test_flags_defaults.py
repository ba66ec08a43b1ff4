"""Issue 26, flags and defaults: what a command line leaves out reaches the library as documented.

* ``mocha reconstruct --overlap`` reaches the sequential matcher (pycolmap's matching call is replaced,
  so no SfM runs);
* ``mocha fuse --out-dir`` and ``mocha eval-dtu --pred DIR`` share one default method name, so the two
  commands with their defaults find each other's files (on a tiny ``mocha synth`` scan with its exact
  GT depth maps as the "estimate");
* without ``--iters``, ``mocha mvs`` and ``mocha stereo`` run the checkpoint's ``config.iters`` and say so
  in their output line;
* the licence pyproject.toml declares is the LICENSE file beside it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.api import load_model
from mocha_mvs.cli import main
from mocha_mvs.data.synthetic import generate_scan, layouts
from mocha_mvs.evaluation.naming import DEFAULT_METHOD, official_name
from mocha_mvs.io.images import write_image
from mocha_mvs.io.pfm import read_pfm, write_pfm

SCAN, W, H, VIEWS, SEED = 1, 96, 72, 6, 5


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    """A synthetic DTU root: test scan ``scan1/``, evaluation GT (``Points/``, ``ObsMask/``), GT depth."""
    root = tmp_path_factory.mktemp("synth")
    generate_scan(root, SCAN, size=(W, H), num_views=VIEWS, seed=SEED, workers=2)
    return root


# ---------------------------------------------------------------------------------------------- --overlap

class _MatcherReached(Exception):
    """Raised by the replaced matching call: the test has what it needs, the rest of SfM is not run."""


@pytest.mark.parametrize("extra, overlap", [(["--overlap", "3"], 3), ([], 10)])
def test_reconstruct_passes_overlap_to_the_sequential_matcher(tmp_path, monkeypatch, extra, overlap):
    pycolmap = pytest.importorskip("pycolmap")
    seen = {}

    def match_sequential(database, *, matching_options, pairing_options, device):
        seen["overlap"] = pairing_options.overlap
        raise _MatcherReached

    monkeypatch.setattr(pycolmap, "extract_features", lambda *args, **kwargs: None)
    # No features were extracted: the count that refuses unreadable photos must not stop SfM before matching.
    monkeypatch.setattr("mocha_mvs.custom.sfm._images_with_features", lambda pycolmap, db: 3)
    monkeypatch.setattr(pycolmap, "match_sequential", match_sequential)
    photos = tmp_path / "photos"
    rng = np.random.default_rng(0)
    for k in range(3):
        write_image(photos / f"{k:03d}.png", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    with pytest.raises(_MatcherReached):
        main(["reconstruct", str(photos), str(tmp_path / "out"), "--matcher", "sequential", "--device", "cpu", *extra])
    assert seen == {"overlap": overlap}


def test_sfm_refuses_an_overlap_below_one(tmp_path, capsys):
    photos = tmp_path / "photos"
    for k in range(2):
        write_image(photos / f"{k}.png", np.zeros((32, 32, 3), np.uint8))
    assert main(["sfm", str(photos), str(tmp_path / "out"), "--matcher", "sequential", "--overlap", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--overlap must be >= 1" in err and len(err.splitlines()) == 1


# ---------------------------------------------------------------------------------------------- --method

def test_fuse_then_eval_dtu_with_the_default_method_find_each_other(synth, tmp_path, capsys):
    depths = tmp_path / "depths"
    for v in range(VIEWS):  # the exact GT depth as the estimate: the fused cloud lies on the surface
        write_pfm(depths / "depth_est" / f"{v:08d}.pfm", read_pfm(layouts.depth_raw_path(synth, SCAN, v)))
    clouds, evals = tmp_path / "clouds", tmp_path / "eval"
    scan_dir = layouts.test_scan_dir(synth, SCAN)  # .../scan1: fuse takes the scan number from the name
    assert main(["fuse", "--scan-dir", str(scan_dir), "--depth-dir", str(depths), "--out-dir", str(clouds),
                 "--quiet"]) == 0
    assert [p.name for p in clouds.iterdir()] == [official_name(DEFAULT_METHOD, SCAN)] == ["mocha001_l3.ply"]
    assert main(["eval-dtu", "--pred", str(clouds), "--dtu-root", str(synth), "--scans", str(SCAN),
                 "--out", str(evals), "--jobs", "1"]) == 0
    doc = json.loads((evals / "results.json").read_text())
    assert doc["settings"]["method"] == DEFAULT_METHOD and set(doc["scans"]) == {str(SCAN)}
    # Exact depth, so what is left is the fusion's averaging and its bilinear lookups between pixels
    # ~3.5 mm apart at this size (f = 174 px at ~600 mm), largest across depth edges: measured 0.21 mm
    # median and 0.71 mm mean. The bounds only say the cloud is the scan's, not some other file's.
    result = doc["scans"][str(SCAN)]
    assert result["median_acc"] < 0.5 and result["acc"] < 2.0
    capsys.readouterr()


# ---------------------------------------------------------------------------------------------- --iters

def test_mvs_without_iters_runs_and_prints_the_checkpoints_value(synth, tmp_path, capsys):
    iters = load_model("mvs-tiny-synth").config.iters
    assert iters == 8  # the README quotes it
    base = ["mvs", "--weights", "mvs-tiny-synth", "--scan-dir", str(layouts.test_scan_dir(synth, SCAN)),
            "--ref-views", "0", "--views", "3", "--max-size", "64", "--no-progress", "--device", "cpu"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert f"{iters} iterations (the checkpoint's config.iters)" in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "b"), "--iters", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 iterations," in out and "config.iters" not in out


def test_stereo_without_iters_runs_and_prints_the_checkpoints_value(tmp_path, capsys):
    iters = load_model("stereo-tiny-synth").config.iters
    rng = np.random.default_rng(1)
    left = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", np.roll(left, -2, axis=1))
    base = ["stereo", "--weights", "stereo-tiny-synth", str(tmp_path / "l.png"), str(tmp_path / "r.png"),
            "--out", str(tmp_path / "d.pfm"), "--device", "cpu"]
    assert main(base) == 0
    assert f"{iters} iterations (the checkpoint's config.iters) on cpu" in capsys.readouterr().out
    assert main([*base, "--iters", "1"]) == 0
    out = capsys.readouterr().out
    assert "1 iterations on cpu" in out and "config.iters" not in out



# ---------------------------------------------------------------------------------------------- licence

def test_the_declared_licence_is_the_license_file():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    repo = Path(__file__).resolve().parents[1]
    project = tomllib.loads((repo / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    text = (repo / "LICENSE").read_text()
    assert text.startswith("MIT License\n\nCopyright (c) 2026 The MoCha-MVS authors\n")
    assert "Permission is hereby granted, free of charge" in text and 'THE SOFTWARE IS PROVIDED "AS IS"' in text
