"""The DTU evaluation of several scans (``mocha eval-dtu``): every input checked before any work
starts, scans in parallel processes, ``results.csv`` and ``results.json`` written atomically once
every scan has succeeded, so a failed run leaves no partial table.

:func:`evaluate_dtu` is the whole run; :func:`plan_scans` and :func:`evaluate_scans` are its two halves.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

from mocha_mvs.data.splits import DTU_TEST
from mocha_mvs.errors import MochaError, MochaInputError
from mocha_mvs.evaluation.dtu import ScanResult
from mocha_mvs.evaluation.naming import DEFAULT_METHOD
from mocha_mvs.evaluation.report import VIS_MAX

__all__ = ["ScanTask", "find_prediction", "plan_scans", "evaluate_scans", "evaluate_dtu"]

_GIB = 1 << 30
_MEMORY_PER_JOB = 4 * _GIB  # a cautious bound for one scan of a few tens of millions of points


@dataclass(frozen=True)
class ScanTask:
    """One scan to evaluate, with everything a worker process needs (picklable)."""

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


def _evaluate(task: ScanTask):
    """One scan, in a worker process or in this one. User errors come back as :class:`_Failed`
    (MochaFormatError does not survive pickling)."""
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


def find_prediction(pred_dir: str | os.PathLike, method: str, scan: int) -> Path:
    """The reconstruction of ``scan`` in ``pred_dir``: ``{method}{scan:03d}_l3.ply``, ``{method}{scan:03d}.ply``
    (``method`` as given or lower-cased, as ``BaseEvalMain_web.m``) or ``scan{scan}.ply``."""
    pred_dir = Path(pred_dir)
    methods = dict.fromkeys((method, method.lower()))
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


def plan_scans(pred: str | os.PathLike, dtu_root: str | os.PathLike, *, scans: list[int] | None = None,
               method: str = DEFAULT_METHOD, seed: int = 0, perm: str | None = None, jobs: int = 0, threads: int = 0,
               vis_dir: str | os.PathLike | None = None,
               vis_max: float = VIS_MAX) -> tuple[list[ScanTask], int]:
    """Resolve and check every input before anything runs; return the tasks and the process count.

    Args:
        pred: the PLY of one scan (``scans`` names it), or a folder (:func:`find_prediction`).
        dtu_root: ``Points/stl/``, ``ObsMask/`` of the DTU evaluation data.
        scans: scan numbers (default: the 22 test scans).
        method: the file prefix in ``pred``.
        seed, perm: the reduction's visiting order: ``default_rng(seed)``, or a permutation file
            (``.mat`` or ``.npy``; with several scans its name contains ``{scan}``).
        jobs: processes (0: as many as CPUs and memory allow); threads: per scan (0: CPUs / jobs).
        vis_dir, vis_max: write error-coloured PLYs there, full colour at ``vis_max`` mm.
    """
    from mocha_mvs.evaluation.dtu_gt import ground_truth_paths
    from mocha_mvs.evaluation.reduce import cpu_workers

    if scans is not None and len(set(scans)) != len(scans):
        raise MochaInputError(f"--scans lists a scan twice: {' '.join(map(str, scans))}")
    pred = Path(pred)
    if not pred.exists():
        raise MochaInputError(f"{pred}: prediction not found")
    if pred.is_file():
        if scans is None or len(scans) != 1:
            raise MochaInputError(f"{pred}: one PLY is one scan; give its number with --scans N")
        preds = {scans[0]: pred}
    else:
        preds = {s: find_prediction(pred, method, s) for s in (scans or list(DTU_TEST))}
    root = Path(dtu_root)
    if not root.is_dir():
        raise MochaInputError(f"{root}: DTU root folder not found")
    missing = [str(p) for s in preds for p in ground_truth_paths(root, s) if not p.is_file()]
    if missing:
        raise MochaInputError(f"ground-truth file(s) not found: {', '.join(missing[:6])}"
                              f"{f' and {len(missing) - 6} more' if len(missing) > 6 else ''}")
    perms: dict[int, str | None] = dict.fromkeys(preds)
    if perm is not None:
        if len(preds) > 1 and "{" not in perm:
            raise MochaInputError(f"--perm {perm}: one permutation fits one scan; with several scans put "
                                  "{scan} in the name")
        for s in preds:
            try:
                path = perm.format(scan=s)
            except (KeyError, IndexError, ValueError) as e:
                raise MochaInputError(f"--perm {perm}: only {{scan}} (e.g. {{scan:03d}}) may stand in braces "
                                      f"({type(e).__name__}: {e})") from None
            if not os.path.isfile(path):
                raise MochaInputError(f"{path}: permutation file not found")
            perms[s] = path
    cpus = cpu_workers(None)
    jobs = jobs if jobs > 0 else max(1, min(len(preds), cpus, _available_memory() // _MEMORY_PER_JOB))
    jobs = min(jobs, len(preds))
    threads = threads if threads > 0 else max(1, cpus // jobs)
    vis_dir = None if vis_dir is None else str(vis_dir)
    tasks = [ScanTask(scan=s, pred=str(p), dtu_root=str(root), seed=seed, perm=perms[s], threads=threads,
                      vis_dir=vis_dir, method=method, vis_max=vis_max) for s, p in preds.items()]
    return tasks, jobs


def evaluate_scans(tasks: list[ScanTask], jobs: int, *, progress: bool = False) -> list[ScanResult]:
    """Evaluate every task (``jobs`` processes) and return the results in task order; the first
    failure stops the run. ``progress``: a progress bar on stderr."""
    from tqdm import tqdm

    results = {}
    bar = tqdm(total=len(tasks), desc="eval-dtu", unit="scan", file=sys.stderr, dynamic_ncols=True,
               disable=not progress)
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


def evaluate_dtu(pred: str | os.PathLike, dtu_root: str | os.PathLike, out: str | os.PathLike, *,
                 scans: list[int] | None = None, method: str = DEFAULT_METHOD, seed: int = 0, perm: str | None = None,
                 jobs: int = 0, threads: int = 0, vis: bool = False, vis_max: float = VIS_MAX,
                 progress: bool = False) -> tuple[list[ScanResult], Path, Path]:
    """Evaluate the scans (:func:`plan_scans` for the arguments) and write ``out/results.csv`` and
    ``out/results.json`` (and, with ``vis``, ``out/vis/``); returns the results and the two paths."""
    from mocha_mvs import __version__
    from mocha_mvs.evaluation.report import write_results

    tasks, jobs = plan_scans(pred, dtu_root, scans=scans, method=method, seed=seed, perm=perm, jobs=jobs,
                             threads=threads, vis_dir=Path(out) / "vis" if vis else None, vis_max=vis_max)
    results = evaluate_scans(tasks, jobs, progress=progress)
    settings = {"method": method, "pred": str(pred), "dtu_root": str(dtu_root),
                "reduction": ("perm " + perm) if perm else f"seed {seed}", "mocha_version": __version__}
    csv_path, json_path = write_results(out, results, settings)
    return results, csv_path, json_path
