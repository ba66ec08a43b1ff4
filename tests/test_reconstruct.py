"""Issue 15: ``mocha reconstruct`` runs sfm -> import -> mvs -> fuse -> mesh and resumes per stage.

The SfM stage's outputs are made from the real DTU cameras (``tests/dtu_hull.py``), so these tests run
without pycolmap and show that finished stages are skipped; ``tests/test_sfm.py`` runs SfM itself.
"""

from __future__ import annotations

import os
import sys

import dtu_hull as dh
import numpy as np
import pytest

from mocha_mvs import zoo
from mocha_mvs.cli import build_parser
from mocha_mvs.custom.reconstruct import DEFAULT_MAX_SIZE, DEFAULT_WEIGHTS, reconstruct, reconstruct_paths
from mocha_mvs.io.ply import read_ply
from mocha_mvs.mesh import DEFAULT_POISSON_DEPTH, DEFAULT_TRIM_QUANTILE

pytestmark = pytest.mark.skipif(not dh.DTU.is_dir(), reason="../shared/data/dtu_scan24 is not present")
VIEWS = [0, 1, 9, 10]  # view 0 and its three best neighbours


def test_reconstruct_runs_every_stage_then_skips_them(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # the SfM outputs exist: pycolmap is not needed
    out = tmp_path / "out"
    dh.sfm_outputs(out, VIEWS)
    photos = dh.photos(tmp_path, VIEWS)
    lines: list[str] = []
    res = reconstruct(photos, out, max_size=128, mesh=True, views=3, progress=False, say=lines.append)
    paths = reconstruct_paths(out)
    assert set(res.seconds) == {"mvs", "fuse", "mesh", "total"} and res.num_views == len(VIEWS)
    assert len(os.listdir(os.path.join(paths["mvs"], "depth_est"))) == len(VIEWS)
    cloud = read_ply(paths["fused"])
    assert len(cloud) == res.num_points > 100
    scale = np.load(dh.DTU / "cameras_sphere.npz")["scale_mat_0"]  # the object's bounding sphere (mm)
    assert np.median(np.linalg.norm(cloud.xyz - scale[:3, 3], axis=1)) < scale[0, 0]
    # On the object, not merely in its sphere: the share of fused points inside the masks of all 45 views
    # that took no part (tests/test_real_data.py's figure). Measured 2026-12-21: 79.1 % of 129 points (the
    # 128 px run keeps few); the floor is 14 points lower (one point is 0.8 %), still far above the 48 % of
    # a plane through the object (tests/test_real_data.py), so a cloud off the object fails.
    from mocha_mvs.demo import mask_share

    others = [v for v in range(49) if v not in VIEWS]
    cams, masks = dh.cams(), dh.masks()
    share = mask_share(cloud.xyz, [cams[v] for v in others], [masks[v] for v in others])
    assert share["points_inside_all"] >= 65.0, share
    mesh = read_ply(paths["mesh"])
    assert mesh.faces is not None and len(mesh.faces) > 100
    mtime = os.path.getmtime(paths["fused"])

    again = reconstruct(photos, out, max_size=128, mesh=True, views=3, progress=False, say=lines.append)
    assert {"fuse", "mesh", "sfm import"} <= set(again.skipped_stages) and "sfm" not in again.seconds
    assert os.path.getmtime(paths["fused"]) == mtime and again.num_points == res.num_points
    assert any("already done" in ln for ln in lines)


def test_default_weights_are_the_bundled_mvs_model_and_the_help_quotes_the_library_defaults():
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["reconstruct"]
    actions = {a.dest: a for a in sub._actions}
    assert actions["weights"].default == DEFAULT_WEIGHTS == "mvs-tiny-synth" and DEFAULT_WEIGHTS in zoo.model_names()
    # None on the command line means the library's default, which the help must quote.
    assert actions["max_size"].default is None and f"(default {DEFAULT_MAX_SIZE};" in actions["max_size"].help
    assert f"(default {DEFAULT_POISSON_DEPTH})" in actions["mesh_depth"].help
    assert f"(default {DEFAULT_TRIM_QUANTILE:g})" in actions["mesh_trim"].help


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_a_gpu_asked_for_without_one_is_refused_before_sfm_starts(tmp_path, capsys):
    from mocha_mvs.cli import main

    photos = dh.photos(tmp_path, VIEWS)
    out = tmp_path / "out"
    rc = main(["reconstruct", str(photos), str(out), "--device", "cuda"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--device cuda" in err[0] and "Traceback" not in err[0]
    assert not out.exists() or not os.listdir(out)  # nothing started
