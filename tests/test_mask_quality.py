"""mocha_mvs.evaluation.mask_quality and tools/real_quality.py on three tiny cameras, shares by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.evaluation.mask_quality import MIN_VISIBLE_DEPTH, mask_quality
from mocha_mvs.io.cams import CamFile, write_cam
from mocha_mvs.io.images import write_image
from mocha_mvs.io.ply import write_ply

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "real_quality.py"

K = np.array([[50.0, 0, 20.0], [0, 50.0, 15.0], [0, 0, 1]])
# One 10 x 10 px box around the principal point, rows 10-19 and columns 15-24, in a 40 x 30 image.
MASK = np.zeros((30, 40), bool)
MASK[10:20, 15:25] = True
# Hand projections, u = 20 + 50 x_cam / z (v = 15 at y = 0, inside the box's rows):
POINTS = np.array([[0.0, 0.0, 10.0],     # a u=20 in; b u=10 out; c u=30 out -> outside 2 of 3
                   [0.2, 0.0, 10.0],     # a u=21 in; b u=11 out; c u=31 out -> outside 2 of 3
                   [0.04, 0.0, 100.0],   # a u=20.02, b 19.02, c 21.02: inside all 3
                   [0.0, 0.0, -5.0],     # behind all three: unseen
                   [0.0, 100.0, 10.0],   # v = 515, below every image: unseen
                   [4.0, 0.0, 10.0],     # a u=40 (off the image); b u=30 out; c u=50 off: outside 1 of 1
                   [1.1, 0.0, 20.0]])    # a u=22.75 in; b 17.75 in; c 27.75 out -> outside 1 of 3


def _cams() -> list[CamFile]:
    """Cameras a at the origin, b at x = +2 and c at x = -2, all looking down +z."""
    out = []
    for cx in (0.0, 2.0, -2.0):
        T = np.eye(4)
        T[0, 3] = -cx
        out.append(CamFile(K=K, cam_T_world=T))
    return out


def test_mask_quality_shares_match_the_hand_counts():
    q = mask_quality(POINTS, _cams(), [MASK] * 3)
    assert q["n_points"] == 7
    assert q["n_unseen"] == 2
    # 5 seen points; only the far one is inside every seeing view's mask.
    assert q["inside_all"] == pytest.approx(100 * 1 / 5)
    # Outside more than 10 % of the seeing views: the two outside 2 of 3, the one outside 1 of 1 and
    # the one outside 1 of 3.
    assert q["speckle"] == pytest.approx(100 * 4 / 5)
    # With a 50 % tolerance, outside 1 of 3 is no longer speckle.
    assert mask_quality(POINTS, _cams(), [MASK] * 3, speckle_fraction=0.5)["speckle"] == pytest.approx(100 * 3 / 5)


def test_mask_quality_agrees_with_mask_share_and_the_geometry_constant():
    from mocha_core.geometry import MIN_VISIBLE_DEPTH as GEOMETRY_MIN_DEPTH
    from mocha_mvs.demo import mask_share

    assert MIN_VISIBLE_DEPTH == GEOMETRY_MIN_DEPTH
    rng = np.random.default_rng(0)
    pts = rng.uniform([-3, -2, -1], [3, 2, 30], size=(500, 3))
    q = mask_quality(pts, _cams(), [MASK] * 3)
    s = mask_share(pts, _cams(), [MASK] * 3)
    assert q["n_points"] - q["n_unseen"] == s["points_seen"]
    assert q["inside_all"] == pytest.approx(s["points_inside_all"])


def test_mask_quality_without_seen_points_and_bad_shapes():
    q = mask_quality(np.array([[0.0, 0.0, -1.0]]), _cams(), [MASK] * 3)
    assert q == {"inside_all": 0.0, "speckle": 0.0, "n_points": 1, "n_unseen": 1}
    with pytest.raises(ValueError, match="N x 3"):
        mask_quality(np.zeros((4, 2)), _cams(), [MASK] * 3)
    with pytest.raises(ValueError, match="masks"):
        mask_quality(POINTS, _cams(), [MASK] * 2)


def test_real_quality_tool_prints_the_figures_and_exits_2_on_bad_input(script, tmp_path, capsys):
    scan = tmp_path / "scan"
    (scan / "cams").mkdir(parents=True)
    (scan / "masks").mkdir()
    for v, cam in enumerate(_cams()):
        write_cam(scan / "cams" / f"{v:08d}_cam.txt", cam)
        write_image(scan / "masks" / f"{v:08d}.png", MASK.astype(np.uint8) * 255)
    ply = tmp_path / "cloud.ply"
    write_ply(ply, POINTS)
    assert script.main([str(scan), str(ply)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "views: 3"
    assert lines[1].startswith("inside_all: 20.00 %")
    assert lines[2].startswith("speckle: 80.00 %")
    assert lines[3] == "points: 7"
    assert lines[4].startswith("unseen: 2 ")
    # Against view a alone: it sees four points (not the one at u = 40), all inside its mask.
    assert script.main([str(scan), str(ply), "--views", "0"]) == 0
    out = capsys.readouterr().out
    assert "inside_all: 100.00 %" in out and "speckle: 0.00 %" in out and "unseen: 3 " in out

    assert script.main([str(tmp_path / "nowhere"), str(ply)]) == 2
    assert script.main([str(scan), str(tmp_path / "missing.ply")]) == 2
    assert script.main([str(scan), str(ply), "--views", "7"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("real_quality: error: ") for e in err)
