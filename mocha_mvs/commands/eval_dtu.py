"""``mocha eval-dtu``: the official DTU point-cloud evaluation of one or more scans.

Every input (predictions, ground-truth files, permutations) is checked before any work starts;
scans run in parallel processes behind a progress bar; ``results.csv`` and ``results.json`` are
written atomically once every scan has succeeded, so a failed run leaves no partial table.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

HELP = "evaluate point clouds or meshes on DTU exactly as the official MATLAB code (accuracy, completeness)"

# The 22 DTU test scans of the MVSNet protocol.
TEST_SCANS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)
_GIB = 1 << 30
_MEMORY_PER_JOB = 4 * _GIB  # a cautious bound for one scan of a few tens of millions of points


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
    p.add_argument("--method", default="mvsnet", help="method name, the file prefix inside --pred (default: mvsnet)")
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


@dataclass(frozen=True)
class _Task:
    scan: int
    pred: str
    dtu_root: str
    seed: int
    perm: str | None
    threads: int
    vis_dir: str | None
    method: str
    vis_max: float


@dataclass(frozen=True)
class _Failed:
    message: str


def _evaluate(task: _Task):
    """One scan, in a worker process or in this one. User errors come back as :class:`_Failed`
    (MochaFormatError does not survive pickling)."""
    from mocha_mvs.errors import MochaError
    from mocha_mvs.evaluation.dtu import evaluate_ply, load_dtu_ground_truth
    from mocha_mvs.evaluation.report import write_error_plys

    try:
        gt = load_dtu_ground_truth(task.dtu_root, task.scan)
        result = evaluate_ply(task.pred, gt, task.seed, task.perm, workers=task.threads,
                              return_distances=task.vis_dir is not None)
        if task.vis_dir is not None:
            write_error_plys(task.vis_dir, result, gt.stl, task.method, task.vis_max)
        return result.without_arrays()
    except MochaError as e:
        return _Failed(str(e))


def _find_prediction(pred_dir: Path, method: str, scan: int) -> Path:
    from mocha_mvs.errors import MochaInputError

    methods = dict.fromkeys((method, method.lower()))  # BaseEvalMain_web.m uses lower(method)
    names = [f"{m}{scan:03d}{tail}.ply" for tail in ("_l3", "") for m in methods] + [f"scan{scan}.ply"]
    for name in names:
        if (pred_dir / name).is_file():
            return pred_dir / name
    raise MochaInputError(f"{pred_dir}: no reconstruction for scan {scan} (looked for {', '.join(names)})")


def _available_memory() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 * _GIB


def _plan(args: argparse.Namespace) -> tuple[list[_Task], int]:
    """Resolve and check every input before anything runs; return the tasks and the process count."""
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.evaluation.dtu_gt import ground_truth_paths
    from mocha_mvs.evaluation.reduce import cpu_workers

    if args.scans is not None and len(set(args.scans)) != len(args.scans):
        raise MochaInputError(f"--scans lists a scan twice: {' '.join(map(str, args.scans))}")
    pred = Path(args.pred)
    if not pred.exists():
        raise MochaInputError(f"{pred}: prediction not found")
    if pred.is_file():
        if args.scans is None or len(args.scans) != 1:
            raise MochaInputError(f"{pred}: one PLY is one scan; give its number with --scans N")
        preds = {args.scans[0]: pred}
    else:
        scans = args.scans or list(TEST_SCANS)
        preds = {s: _find_prediction(pred, args.method, s) for s in scans}
    root = Path(args.dtu_root)
    if not root.is_dir():
        raise MochaInputError(f"{root}: DTU root folder not found")
    missing = [str(p) for s in preds for p in ground_truth_paths(root, s) if not p.is_file()]
    if missing:
        raise MochaInputError(f"ground-truth file(s) not found: {', '.join(missing[:6])}"
                              f"{f' and {len(missing) - 6} more' if len(missing) > 6 else ''}")
    perms: dict[int, str | None] = dict.fromkeys(preds)
    if args.perm is not None:
        if len(preds) > 1 and "{" not in args.perm:
            raise MochaInputError(f"--perm {args.perm}: one permutation fits one scan; with several scans put "
                                  "{scan} in the name")
        for s in preds:
            try:
                path = args.perm.format(scan=s)
            except (KeyError, IndexError, ValueError) as e:
                raise MochaInputError(f"--perm {args.perm}: only {{scan}} (e.g. {{scan:03d}}) may stand in braces "
                                      f"({type(e).__name__}: {e})") from None
            if not os.path.isfile(path):
                raise MochaInputError(f"{path}: permutation file not found")
            perms[s] = path
    cpus = cpu_workers(None)
    jobs = args.jobs if args.jobs > 0 else max(1, min(len(preds), cpus, _available_memory() // _MEMORY_PER_JOB))
    jobs = min(jobs, len(preds))
    threads = args.threads if args.threads > 0 else max(1, cpus // jobs)
    vis_dir = str(Path(args.out) / "vis") if args.vis else None
    tasks = [_Task(scan=s, pred=str(p), dtu_root=str(root), seed=args.seed, perm=perms[s], threads=threads,
                   vis_dir=vis_dir, method=args.method, vis_max=args.vis_max) for s, p in preds.items()]
    return tasks, jobs


def _run_all(tasks: list[_Task], jobs: int) -> list:
    """Evaluate every task and return the results in task order; the first failure stops the run."""
    from tqdm import tqdm

    from mocha_mvs.errors import MochaError

    results = {}
    bar = tqdm(total=len(tasks), desc="eval-dtu", unit="scan", file=sys.stderr, dynamic_ncols=True)
    try:
        if jobs == 1:
            for t in tasks:
                results[t.scan] = r = _evaluate(t)
                if isinstance(r, _Failed):
                    raise MochaError(r.message)
                bar.set_postfix_str(f"scan {t.scan}: overall {r.overall:.4f}")
                bar.update()
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            # spawn: fresh interpreters, no threads inherited mid-flight (tqdm and the kd-tree pools use them).
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
                futures = {ex.submit(_evaluate, t): t for t in tasks}
                for f in as_completed(futures):
                    r = f.result()
                    if isinstance(r, _Failed):
                        for g in futures:
                            g.cancel()
                        raise MochaError(r.message)
                    results[futures[f].scan] = r
                    bar.set_postfix_str(f"scan {r.scan}: overall {r.overall:.4f}")
                    bar.update()
    finally:
        bar.close()
    return [results[t.scan] for t in tasks]


def run(args: argparse.Namespace) -> int:
    from mocha_mvs import __version__
    from mocha_mvs.evaluation.report import markdown_table, write_results

    tasks, jobs = _plan(args)
    results = _run_all(tasks, jobs)
    settings = {"method": args.method, "pred": str(args.pred), "dtu_root": str(args.dtu_root),
                "reduction": ("perm " + args.perm) if args.perm else f"seed {args.seed}",
                "mocha_version": __version__}
    csv_path, json_path = write_results(args.out, results, settings)
    print(markdown_table(results, args.method))
    print(f"wrote {csv_path} and {json_path}")
    return 0

