"""The DTU evaluator against the official code's numbers (Octave), MATLAB's edge-case rules, an
analytic scene, the reduction against MATLAB's loop, MeshSupSamp against its C++ loops, the CLI,
and every bad input.

The synthetic case of ``../shared/reference/dtu_eval`` is generated once per test session (about
20 s); the three evaluations on it take a few seconds each.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio

from mocha_mvs.cli import main
from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.evaluation import reduce as reduce_mod
from mocha_mvs.evaluation.dtu import (
    DTUGroundTruth,
    above_plane,
    evaluate_ply,
    evaluate_scan,
    in_cube_grid,
    load_dtu_ground_truth,
    points_in_mask,
    round_half_away,
)
from mocha_mvs.evaluation.mesh_sampling import mesh_sup_samp
from mocha_mvs.evaluation.reduce import (
    greedy_in_order,
    load_permutation,
    neighbour_pairs,
    reduce_points,
    reduce_points_reference,
    visiting_order,
)
from mocha_mvs.evaluation.report import error_colours, write_results
from mocha_mvs.io.ply import write_ply

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "dtu_eval"
NUMBERS = json.loads((REF / "reference_numbers.json").read_text())
THIN = NUMBERS["thin001 (deterministic: reducePts_haa is the identity)"]
REPLAY = NUMBERS["mvsnet001 with permutation perm_mvsnet001_octave_seed0.mat (exact replay)"]
# reference_numbers.json key -> ScanResult attribute
FIELDS = {"nIn": "n_in", "nReduced": "n_reduced", "nDataInMask": "n_data_in_mask", "nData": "n_data",
          "nStlAbovePlane": "n_stl_above_plane", "nStl": "n_stl", "acc": "acc", "comp": "comp",
          "overall": "overall", "MedData": "median_acc", "MedStl": "median_comp", "VarData": "var_acc",
          "VarStl": "var_comp"}


# ----------------------------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="session")
def dtu_case(tmp_path_factory) -> Path:
    """The reference case, made by its generator with the default seed (as reference_numbers.json)."""
    out = tmp_path_factory.mktemp("dtu_case")
    done = subprocess.run([sys.executable, str(REF / "make_case.py"), "--out", str(out)], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, f"make_case.py failed:\n{done.stderr}"
    return out


@pytest.fixture(scope="session")
def case_gt(dtu_case) -> DTUGroundTruth:
    return load_dtu_ground_truth(dtu_case, 1)


def _assert_matches_octave(result, expected: dict, rel: float = 1e-9) -> None:
    for key, attr in FIELDS.items():
        got, want = getattr(result, attr), expected[key]
        if key.startswith("n"):
            assert got == want, f"{key}: {got} != {want}"
        else:
            assert abs(got - want) <= rel * abs(want), f"{key}: {got!r} vs Octave {want!r}"


def _write_gt(root: Path, scan: int, stl: np.ndarray, mask: np.ndarray, bb: np.ndarray, res: float,
              plane: np.ndarray) -> None:
    """The DTU layout, as dtu_evaluation.md describes it (and as make_case.py writes it)."""
    write_ply(root / "Points" / "stl" / f"stl{scan:03d}_total.ply", stl)
    (root / "ObsMask").mkdir(parents=True, exist_ok=True)
    sio.savemat(root / "ObsMask" / f"ObsMask{scan}_10.mat",
                {"ObsMask": mask, "BB": np.asarray(bb, dtype=np.float64), "Res": np.array([[res]])},
                do_compression=True)
    sio.savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": np.asarray(plane, dtype=np.float64).reshape(4, 1)})


def _plane_scene(root: Path, scan: int = 1, delta: float = 0.1, spacing: float = 0.25) -> np.ndarray:
    """GT: the plane z = 0 sampled on a square grid (200 x 160 points); returns the prediction: the
    same grid shifted by ``delta`` along z. The spacing is above 0.2 mm, so nothing is reduced, and
    the nearest neighbour of every point is the one straight above or below it."""
    x, y = np.meshgrid(np.arange(200) * spacing, np.arange(160) * spacing, indexing="ij")
    stl = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1) + [10.0, 20.0, 0.0]
    bb = np.array([stl.min(0) - 5.0, stl.max(0) + 5.0])
    shape = tuple(int(n) for n in np.floor((bb[1] - bb[0]) / 1.0) + 1)
    _write_gt(root, scan, stl, np.ones(shape, dtype=bool), bb, 1.0, np.array([0.0, 0.0, 1.0, 1.0]))
    return stl + [0.0, 0.0, delta]


# ---------------------------------------------------------------------------------- exactness vs Octave

def test_thin_case_matches_octave_exactly(dtu_case, case_gt):
    result = evaluate_ply(dtu_case / "Points" / "thin" / "thin001_l3.ply", case_gt)
    _assert_matches_octave(result, THIN)


def test_dense_case_with_octave_permutation_matches_exactly(dtu_case, case_gt):
    result = evaluate_ply(dtu_case / "Points" / "mvsnet" / "mvsnet001_l3.ply", case_gt,
                          perm=REF / "perm_mvsnet001_octave_seed0.mat")
    _assert_matches_octave(result, REPLAY)


def test_dense_case_seeded_is_within_permutation_spread(dtu_case, case_gt):
    result = evaluate_ply(dtu_case / "Points" / "mvsnet" / "mvsnet001_l3.ply", case_gt, seed=0)
    for key in ("acc", "comp", "overall"):
        assert abs(getattr(result, key) - REPLAY[key]) < 5e-4, key
    assert abs(result.n_reduced - REPLAY["nReduced"]) < 2000
    assert (result.n_in, result.n_stl_above_plane) == (REPLAY["nIn"], REPLAY["nStlAbovePlane"])


# ----------------------------------------------------------------------------- analytic and rule tests

def test_plane_shifted_by_delta_gives_delta(tmp_path):
    pred = _plane_scene(tmp_path, delta=0.1)
    result = evaluate_scan(pred, load_dtu_ground_truth(tmp_path, 1))
    assert result.n_reduced == result.n_in == len(pred)
    assert result.acc == pytest.approx(0.1, abs=1e-12)
    assert result.comp == pytest.approx(0.1, abs=1e-12)
    assert result.overall == pytest.approx(0.1, abs=1e-12)
    assert result.n_data == result.n_stl == len(pred)
    assert result.var_acc == pytest.approx(0.0, abs=1e-20)


def test_round_half_away_is_matlab_round():
    x = np.array([0.5, 1.5, 2.5, -0.5, -2.5, 2.4999999999999996, 0.49999999999999994, 3.0, 7.2])
    assert round_half_away(x).tolist() == [1, 2, 3, -1, -3, 2, 0, 3, 7]


def test_mask_voxel_rule_ties_round_away_and_are_one_based():
    bb = np.array([[0.0, 0.0, 0.0], [4.0, 4.0, 4.0]])
    mask = np.zeros((5, 5, 5), dtype=bool)
    mask[2, 0, 0] = True  # 1-based voxel (3, 1, 1): centre at x = 2
    # x = 1.5 is the tie (q - BB1)/Res + 1 = 2.5: MATLAB rounds to 3 (numpy's round would give 2).
    q = np.array([[1.5, 0.0, 0.0], [1.4999, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, -0.5, 0.0], [2.0, -0.5001, 0.0],
                  [2.5, 0.0, 0.0]])
    assert points_in_mask(q, mask, bb, 1.0).tolist() == [True, False, True, True, False, False]


def test_cube_grid_rule():
    bb = np.array([[0.0, 0.0, 0.0], [100.0, 30.0, 130.0]])  # floor(range/60) = 1, 0, 2
    q = np.array([[0.0, 0.0, 0.0], [119.999, 59.999, 179.999], [120.0, 0.0, 0.0], [0.0, 60.0, 0.0],
                  [-1e-9, 0.0, 0.0], [50.0, 10.0, 180.0]])
    assert in_cube_grid(q, bb).tolist() == [True, True, False, False, False, False]


def test_points_below_bb_in_mask_keep_60_and_cuts_are_strict(tmp_path):
    """MATLAB's edge cases: a point in the first voxel layer but below BB(1,:) gets Ddata = 60 (not
    counted); a distance of exactly 20 is dropped; an STL point on the plane does not count."""
    stl = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 40.0], [5.0, 0.0, 0.0]])
    bb = np.array([[-0.2, -10.0, -10.0], [30.0, 10.0, 60.0]])
    mask = np.ones((31, 21, 71), dtype=bool)
    plane = np.array([-1.0, 0.0, 0.0, 5.0])  # counts x < 5: the third STL point lies on it
    _write_gt(tmp_path, 7, stl, mask, bb, 1.0, plane)
    gt = load_dtu_ground_truth(tmp_path, 7)
    pred = np.array([[-0.3, 0.0, 0.0],     # voxel 1 (round(0.9) = 1) but below BB1: never searched
                     [0.0, 0.0, 20.0],     # exactly 20 from both STL points: dropped
                     [0.0, 0.0, 39.5],     # 0.5 from the 2nd STL point: counted
                     [0.0, 0.0, 1.0]])     # 1.0: counted
    r = evaluate_scan(pred, gt, return_distances=True)
    assert r.n_data_in_mask == 4 and r.n_data == 2
    assert r.acc == pytest.approx(0.75, abs=1e-12)
    assert r.d_data[np.argmin(np.abs(r.reduced_xyz[:, 0] + 0.3))] == 60.0
    assert r.n_stl_above_plane == 2 and r.stl_above_plane.tolist() == [True, True, False]
    # The STL-to-data search targets every reduced point, even one outside the mask or the grid.
    assert r.n_stl == 2 and r.comp == pytest.approx((0.3 + 0.5) / 2, abs=1e-12)
    assert above_plane(np.array([[5.0, 0.0, 0.0]]), plane).tolist() == [False]


# ------------------------------------------------------------------------------------------ reduction

def _cloud(rng, n: int, extent: float) -> np.ndarray:
    """Points on a noisy bumpy sheet, dense enough for many 0.2 mm pairs."""
    xy = rng.uniform(0, extent, (n, 2))
    z = 0.3 * np.sin(xy[:, 0]) + rng.normal(0, 0.05, n)
    return np.column_stack([xy, z]).astype(np.float32).astype(np.float64)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reduction_equals_matlab_loop(seed):
    rng = np.random.default_rng(seed)
    xyz = _cloud(rng, 3000, 3.0)
    xyz[10] = xyz[11]  # a duplicate (distance 0)
    order = visiting_order(len(xyz), seed)
    want = reduce_points_reference(xyz, order)
    assert 0 < want.sum() < len(xyz)
    assert np.array_equal(reduce_points(xyz, order), want)
    assert np.array_equal(reduce_points(xyz, order, block_points=700), want)  # rank blocks


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_neighbour_pairs_in_slabs_equal_brute_force(monkeypatch, dtype):
    xyz = _cloud(np.random.default_rng(5), 2500, 3.0).astype(dtype)
    monkeypatch.setattr(reduce_mod, "_MIN_SLAB_POINTS", 100)  # force 3 slabs
    i, j = neighbour_pairs(xyz, 0.2, workers=3)
    x = xyz.astype(np.float64)
    d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    a, b = np.nonzero(np.triu(d <= 0.2, k=1))
    assert sorted(zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist())) == sorted(zip(a.tolist(), b.tolist()))


def test_adversarial_order_falls_back_to_the_loop():
    """The identity order on points 0.15 mm apart along a line: a dependency chain of N/2 rounds."""
    xyz = np.column_stack([np.arange(400) * 0.15, np.zeros(400), np.zeros(400)])
    order = np.arange(400)
    keep = reduce_points(xyz, order)
    assert np.array_equal(keep, reduce_points_reference(xyz, order))
    assert keep.tolist() == [k % 2 == 0 for k in range(400)]


def test_greedy_without_pairs_keeps_everything():
    keep = greedy_in_order(np.zeros(0, np.int32), np.zeros(0, np.int32), np.arange(5))
    assert keep.all() and keep.shape == (5,)


def test_permutation_files(tmp_path):
    p = np.random.default_rng(0).permutation(6)
    sio.savemat(tmp_path / "p.mat", {"p": (p + 1).astype(np.float64)[None, :]})  # as MATLAB saves randperm
    np.save(tmp_path / "p1.npy", p + 1)
    np.save(tmp_path / "p0.npy", p)
    for name in ("p.mat", "p1.npy", "p0.npy"):
        assert load_permutation(tmp_path / name, 6).tolist() == p.tolist()
    with pytest.raises(MochaInputError, match="has 6 entries but the point cloud has 7"):
        load_permutation(tmp_path / "p.mat", 7)
    np.save(tmp_path / "dup.npy", np.array([1, 1, 2]))
    with pytest.raises(MochaInputError, match="dup.npy: not a permutation"):
        load_permutation(tmp_path / "dup.npy", 3)
    np.save(tmp_path / "frac.npy", np.array([1.5, 2.0, 3.0]))
    with pytest.raises(MochaInputError, match="frac.npy: the permutation holds non-integer values"):
        load_permutation(tmp_path / "frac.npy", 3)
    sio.savemat(tmp_path / "q.mat", {"q": p[None, :]})
    with pytest.raises(MochaFormatError, match=r"q\.mat: expected the variable\(s\) p; the file holds q"):
        load_permutation(tmp_path / "q.mat", 6)
    with pytest.raises(MochaInputError, match="missing.mat: permutation file not found"):
        load_permutation(tmp_path / "missing.mat", 6)


# ---------------------------------------------------------------------------------------- MeshSupSamp

def _mesh_sup_samp_loops(q: np.ndarray, tri: np.ndarray, thresh: float) -> np.ndarray:
    """MeshSupSamp.cpp, loop for loop."""
    out = [tuple(p) for p in q]
    for t in tri:
        q0, q1, q2 = q[t[0]], q[t[1]], q[t[2]]
        v1, v2 = q1 - q0, q2 - q0
        l1 = math.sqrt(v1[0] * v1[0] + v1[1] * v1[1] + v1[2] * v1[2])
        l2 = math.sqrt(v2[0] * v2[0] + v2[1] * v2[1] + v2[2] * v2[2])
        c = (v1[1] * v2[2] - v1[2] * v2[1], v1[2] * v2[0] - v1[0] * v2[2], v1[0] * v2[1] - v1[1] * v2[0])
        area2 = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            thr = thresh * np.sqrt(np.float64(l1 * l2) / np.float64(area2))
            n1, n2 = np.floor(l1 / thr), np.floor(l2 / thr)
        c1 = 0.0
        while c1 <= n1:
            c2 = 0.0
            while c2 <= n2:
                with np.errstate(divide="ignore"):
                    k1, k2 = (c1 + 0.5) / n1, (c2 + 0.5) / n2
                if k1 + k2 < 1:
                    out.append(tuple(k1 * v1 + k2 * v2 + q0))
                c2 += 1
            c1 += 1
    return np.array(out)


def test_mesh_sup_samp_equals_the_mex_loops():
    rng = np.random.default_rng(3)
    q = rng.uniform(0, 2.0, (30, 3)).astype(np.float32).astype(np.float64)
    tri = rng.integers(0, 30, (40, 3))
    tri[0] = [0, 0, 1]  # degenerate: zero area
    tri[1] = [2, 2, 2]  # degenerate: a point
    want = _mesh_sup_samp_loops(q, tri, 0.2)
    got = mesh_sup_samp(q, tri, 0.2, max_candidates=50)  # many chunks
    assert len(want) > 3 * len(q)
    assert np.array_equal(got, want)


def test_mesh_ply_is_upsampled_before_evaluation(tmp_path):
    """A mesh of the plane shifted by 2 mm (two big triangles) evaluates like the shifted plane; the
    samples sit up to 0.18 mm sideways of the STL grid, which adds at most 0.008 mm at 2 mm."""
    import plyfile

    pred = _plane_scene(tmp_path, delta=2.0)
    lo, hi = pred.min(0), pred.max(0)
    verts = np.array([(lo[0], lo[1], 2.0), (hi[0], lo[1], 2.0), (hi[0], hi[1], 2.0), (lo[0], hi[1], 2.0)],
                     dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    faces = np.array([([0, 1, 2],), ([0, 2, 3],)], dtype=[("vertex_indices", "i4", (3,))])
    path = tmp_path / "mesh.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(verts, "vertex"),
                     plyfile.PlyElement.describe(faces, "face")]).write(str(path))
    r = evaluate_ply(path, load_dtu_ground_truth(tmp_path, 1))
    assert r.n_in > 10_000 and r.n_reduced < r.n_in
    assert 2.0 <= r.acc < 2.008 and 2.0 <= r.comp < 2.01


# ---------------------------------------------------------------------------------------------- CLI

def test_cli_two_scans_in_parallel_processes(tmp_path, capsys):
    gt_root, preds = tmp_path / "gt", tmp_path / "preds"
    for scan, delta in ((1, 0.1), (4, 0.3)):
        pred = _plane_scene(gt_root, scan, delta)
        write_ply(preds / f"mine{scan:03d}_l3.ply", pred)
        np.save(tmp_path / f"perm{scan:03d}.npy", np.arange(len(pred))[::-1] + 1)
    out = tmp_path / "out"
    code = main(["eval-dtu", "--pred", str(preds), "--dtu-root", str(gt_root), "--scans", "1", "4",
                 "--out", str(out), "--method", "mine", "--jobs", "2", "--vis",
                 "--perm", str(tmp_path / "perm{scan:03d}.npy")])
    assert code == 0
    doc = json.loads((out / "results.json").read_text())
    assert set(doc["scans"]) == {"1", "4"}
    assert doc["scans"]["4"]["acc"] == pytest.approx(0.3, abs=1e-6)
    assert {"acc", "comp", "overall", "n_data", "n_stl"} <= set(doc["scans"]["1"])
    assert doc["mean"]["overall"] == pytest.approx(0.2, abs=1e-6) and doc["mean"]["n_scans"] == 2
    assert doc["settings"]["reduction"].startswith("perm ")
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0].startswith("scan,acc,comp,overall,n_data,n_stl") and rows[-1].startswith("mean,")
    assert "| **mean** (2) |" in capsys.readouterr().out
    assert (out / "vis" / "mine001_acc.ply").is_file() and (out / "vis" / "mine004_comp.ply").is_file()


def _bad_input_setup(tmp_path: Path) -> tuple[Path, Path]:
    root = tmp_path / "gt"
    pred = tmp_path / "pred.ply"
    write_ply(pred, _plane_scene(root, 1))
    return root, pred


@pytest.mark.parametrize("breakage, message", [
    (lambda root, pred: (root / "ObsMask" / "ObsMask1_10.mat").unlink(), "ObsMask1_10.mat"),
    (lambda root, pred: (root / "ObsMask" / "Plane1.mat").unlink(), "Plane1.mat"),
    (lambda root, pred: (root / "Points" / "stl" / "stl001_total.ply").unlink(), "stl001_total.ply"),
    (lambda root, pred: sio.savemat(root / "ObsMask" / "ObsMask1_10.mat", {"ObsMask": np.ones((2, 2, 2))}),
     "ObsMask1_10.mat: expected the variable(s) BB, Res"),
    (lambda root, pred: sio.savemat(root / "ObsMask" / "Plane1.mat", {"Q": np.ones((4, 1))}),
     "Plane1.mat: expected the variable(s) P"),
    (lambda root, pred: sio.savemat(root / "ObsMask" / "Plane1.mat", {"P": np.ones((1, 4))}),
     "Plane1.mat: P must be a finite 4 x 1 double"),
    (lambda root, pred: (root / "ObsMask" / "ObsMask1_10.mat").write_bytes(b"\x00garbage" * 40),
     "ObsMask1_10.mat: not a readable MATLAB .mat file"),
    (lambda root, pred: pred.write_text("not a ply\n"), "pred.ply: not a readable PLY file"),
    (lambda root, pred: write_ply(pred, np.zeros((0, 3))), "pred.ply: the point cloud is empty"),
    (lambda root, pred: write_ply(pred, np.array([[0.0, 1.0, np.nan], [0.0, 0.0, 0.0]])),
     "pred.ply: 1 of 2 points have NaN or infinite coordinates"),
    (lambda root, pred: write_ply(root / "Points" / "stl" / "stl001_total.ply", np.zeros((0, 3))),
     "stl001_total.ply: the point cloud is empty"),
])
def test_bad_input_is_one_clear_line_and_writes_nothing(tmp_path, capsys, breakage, message):
    root, pred = _bad_input_setup(tmp_path)
    breakage(root, pred)
    out = tmp_path / "out"
    assert main(["eval-dtu", "--pred", str(pred), "--dtu-root", str(root), "--scans", "1", "--out", str(out)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_bad_arguments_are_clear(tmp_path, capsys):
    root, pred = _bad_input_setup(tmp_path)
    np.save(tmp_path / "short.npy", np.arange(3))
    cases = [
        (["--pred", str(pred), "--scans", "1", "4"], "one PLY is one scan"),
        (["--pred", str(tmp_path), "--scans", "2"], "no reconstruction for scan 2 (looked for mocha002_l3.ply"),
        (["--pred", str(pred), "--scans", "1", "--perm", str(tmp_path / "nope.mat")], "nope.mat: permutation file"),
        (["--pred", str(pred), "--scans", "1", "--perm", str(tmp_path / "short.npy")],
         "short.npy: the permutation has 3 entries but the point cloud has 32000 points"),
        (["--pred", str(pred), "--scans", "1", "1"], "--scans lists a scan twice"),
        (["--pred", str(tmp_path / "none.ply"), "--scans", "1"], "none.ply: prediction not found"),
    ]
    for args, message in cases:
        out = tmp_path / "out"
        assert main(["eval-dtu", "--dtu-root", str(root), "--out", str(out), *args]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) <= 3, err  # the error line (+ progress bar)
        assert not out.exists()


def test_bad_ground_truth_shapes(tmp_path):
    root, _ = _bad_input_setup(tmp_path)
    mat = root / "ObsMask" / "ObsMask1_10.mat"
    sio.savemat(mat, {"ObsMask": np.ones((2, 2, 2), bool), "BB": np.zeros((3, 2)), "Res": np.array([[1.0]])})
    with pytest.raises(MochaFormatError, match="BB must be a finite 2 x 3 double"):
        load_dtu_ground_truth(root, 1)
    sio.savemat(mat, {"ObsMask": np.ones((2, 2), bool), "BB": np.zeros((2, 3)), "Res": np.array([[1.0]])})
    with pytest.raises(MochaFormatError, match="ObsMask must be a non-empty 3-D logical array"):
        load_dtu_ground_truth(root, 1)
    sio.savemat(mat, {"ObsMask": np.ones((2, 2, 2), bool), "BB": np.zeros((2, 3)), "Res": np.array([[1.0, 2.0]])})
    with pytest.raises(MochaFormatError, match="Res must be one positive number"):
        load_dtu_ground_truth(root, 1)


def test_bad_arrays_through_the_api(tmp_path):
    _plane_scene(tmp_path)
    gt = load_dtu_ground_truth(tmp_path, 1)
    with pytest.raises(MochaInputError, match="prediction: the point cloud is empty"):
        evaluate_scan(np.zeros((0, 3)), gt)
    with pytest.raises(MochaInputError, match="cloud.ply: 1 of 2 points have NaN"):
        evaluate_scan(np.array([[0.0, 0.0, np.inf], [1.0, 1.0, 1.0]]), gt, label="cloud.ply")
    with pytest.raises(MochaInputError, match="faces must be F x 3 vertex indices in 0..1"):
        evaluate_scan(np.zeros((2, 3)), gt, faces=np.array([[0, 1, 2]]))
    with pytest.raises(MochaInputError, match="has 3 entries but the point cloud has 2 points"):
        evaluate_scan(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), gt, perm=np.array([1, 2, 3]))


# ------------------------------------------------------------------------------------------- reports

def test_results_json_shape_and_nan_as_null(tmp_path):
    from mocha_mvs.evaluation.dtu import ScanResult

    nan = float("nan")
    r = ScanResult(scan=3, acc=nan, comp=0.5, overall=nan, n_data=0, n_stl=10, median_acc=nan, var_acc=nan,
                   median_comp=0.4, var_comp=0.1, n_in=5, n_reduced=5, n_data_in_mask=0, n_stl_above_plane=12)
    _, json_path = write_results(tmp_path, [r])
    doc = json.loads(json_path.read_text())
    assert doc["scans"]["3"]["acc"] is None and doc["scans"]["3"]["comp"] == 0.5 and doc["mean"]["acc"] is None


def test_error_colours_follow_baseeval2obj():
    rgb = error_colours(np.array([0.0, 10.0, 25.0, 0.0, 10.0]), np.array([True, True, True, False, False]))
    assert rgb.tolist() == [[1, 1, 1], [1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 1, 0]]
