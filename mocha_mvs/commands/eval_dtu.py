"""``mocha eval-dtu``: the official DTU point-cloud evaluation of one or more scans.

Every input (predictions, ground-truth files, permutations) is checked before any work starts;
scans run in parallel processes behind a progress bar; ``results.csv`` and ``results.json`` are
written atomically once every scan has succeeded, so a failed run leaves no partial table
(:func:`mocha_mvs.evaluation.batch.evaluate_dtu`).
"""

from __future__ import annotations

import argparse

from mocha_mvs.evaluation.naming import DEFAULT_METHOD

HELP = "evaluate point clouds or meshes on DTU exactly as the official MATLAB code (accuracy, completeness)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, metavar="PLY_OR_DIR",
                   help="the PLY of one scan, or a folder with one PLY per scan named {method}{scan:03d}_l3.ply "
                        "(also accepted: {method}{scan:03d}.ply, scan{scan}.ply); a PLY with faces is a mesh "
                        "and is upsampled by MeshSupSamp")
    p.add_argument("--dtu-root", required=True, metavar="MVS_DATA",
                   help="DTU evaluation data: Points/stl/stl{scan:03d}_total.ply, ObsMask/ObsMask{scan}_10.mat, "
                        "ObsMask/Plane{scan}.mat")
    p.add_argument("--scans", type=int, nargs="+", default=None, metavar="N",
                   help="scan numbers (default: the 22 test scans; exactly one with a PLY --pred)")
    p.add_argument("--out", required=True, help="output folder for results.csv, results.json and vis/")
    p.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"method name, the file prefix inside --pred (default: {DEFAULT_METHOD}, as mocha fuse's)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the 0.2 mm reduction's visiting order, numpy default_rng(seed).permutation "
                        "(default: 0)")
    p.add_argument("--perm", default=None, metavar="FILE",
                   help="replay a visiting permutation instead: .mat (variable p, 1-based, as MATLAB's randperm) "
                        "or .npy; with several scans the name must contain {scan} (e.g. perm{scan:03d}.mat)")
    p.add_argument("--jobs", type=int, default=0,
                   help="scans evaluated at once in separate processes (default: as many as CPUs and memory allow)")
    p.add_argument("--threads", type=int, default=0, help="threads per scan (default: CPUs / jobs)")
    p.add_argument("--vis", action="store_true",
                   help="also write error-coloured PLYs OUT/vis/{method}{scan:03d}_acc.ply and _comp.ply")
    p.add_argument("--vis-max", type=float, default=10.0, help="distance (mm) of full colour in --vis (default: 10)")


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.evaluation.batch import evaluate_dtu
    from mocha_mvs.evaluation.report import markdown_table

    results, csv_path, json_path = evaluate_dtu(
        args.pred, args.dtu_root, args.out, scans=args.scans, method=args.method, seed=args.seed, perm=args.perm,
        jobs=args.jobs, threads=args.threads, vis=args.vis, vis_max=args.vis_max, progress=True)
    print(markdown_table(results, args.method))
    print(f"wrote {csv_path} and {json_path}")
    return 0
