#!/usr/bin/env python3
"""Benchmark ``mocha eval-dtu`` on the synthetic DTU cases against DTUeval-python's recorded times.

Builds the cases with ``../shared/reference/dtu_eval/make_case.py`` into a cache folder (once):

* ``2m``: the default case, a 2.08 M-point reconstruction (``--no_thin``; the reconstruction is the
  same as with the thin variant);
* ``8m``: ``--recon_scale 4 --no_thin``, 8.30 M points;
* ``30m`` (only with ``--with-30m``; not for CI): ``--recon_scale 14.4 --no_thin``, about 30 M points.

Each run is a fresh ``python -m mocha_mvs eval-dtu`` process (interpreter start, imports, PLY and
ground-truth reading included, as the baselines were timed with ``/usr/bin/time``); its wall time,
CPU time and peak RSS (``wait4``) are recorded. It prints the median over ``--repeats`` runs, the
ratio to DTUeval-python's time on a 2-core machine (19 s and 95 s, ``../shared/specs/dtu_evaluation.md``
section 7; not rerun here) and the load average, because shared machines are noisy: compare the CPU
seconds when the load is high.

Usage: ``python bench/eval_speed.py [--cache DIR] [--repeats 3] [--threads 2] [--with-30m]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAKE_CASE = ROOT.parent / "shared" / "reference" / "dtu_eval" / "make_case.py"
# name -> (make_case.py arguments, DTUeval-python seconds on the spec's 2-core machine or None)
CASES = {
    "2m": (["--no_thin"], 19.0),
    "8m": (["--recon_scale", "4", "--no_thin"], 95.0),
    "30m": (["--recon_scale", "14.4", "--no_thin"], None),
}
TARGET_RATIO = 0.25  # at most 1/4 of DTUeval-python's time
MEMORY_TARGET_GB = {"8m": 1.5, "30m": 8.0}


def build_case(cache: Path, name: str) -> Path:
    out = cache / f"case_{name}"
    if (out / "truth.json").is_file():
        return out
    args = CASES[name][0]
    print(f"building case {name} ({' '.join(args)}) in {out} ...", flush=True)
    t = time.perf_counter()
    subprocess.run([sys.executable, str(MAKE_CASE), "--out", str(out), *args], check=True, stdout=subprocess.DEVNULL)
    print(f"  built in {time.perf_counter() - t:.0f} s", flush=True)
    return out


def run_once(case: Path, threads: int) -> dict:
    """One evaluation in a fresh process: wall s, CPU s, peak RSS GB, and its results.json."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "mocha_mvs", "eval-dtu", "--pred", str(case / "Points" / "mvsnet" /
                                                                        "mvsnet001_l3.ply"),
               "--dtu-root", str(case), "--scans", "1", "--out", out, "--jobs", "1"]
        if threads:
            cmd += ["--threads", str(threads)]
        load = os.getloadavg()[0]
        with tempfile.TemporaryFile() as err:
            t = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT)
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - t
            proc.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4
            if proc.returncode != 0:
                err.seek(0)
                raise RuntimeError(f"eval-dtu failed:\n{err.read().decode()}")
        scan = json.loads((Path(out) / "results.json").read_text())["scans"]["1"]
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss_gb": usage.ru_maxrss * 1024 / 1e9,
            "load": load, "scan": scan}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mocha-mvs" / "dtu-eval-bench"
    ap.add_argument("--cache", type=Path, default=default_cache, help=f"case folder (default: {default_cache})")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="--threads of eval-dtu (default: all CPUs)")
    ap.add_argument("--cases", nargs="+", default=["2m", "8m"], choices=sorted(CASES))
    ap.add_argument("--with-30m", action="store_true", help="also the 30 M-point case (one run; builds ~1.5 GB)")
    args = ap.parse_args()
    names = list(args.cases) + (["30m"] if args.with_30m and "30m" not in args.cases else [])
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start", flush=True)
    rows = []
    for name in names:
        case = build_case(args.cache, name)
        runs = [run_once(case, args.threads) for _ in range(1 if name == "30m" else args.repeats)]
        walls = [r["wall"] for r in runs]
        row = {"case": name, "points": runs[0]["scan"]["n_in"], "wall": statistics.median(walls),
               "wall_min": min(walls), "wall_max": max(walls), "cpu": statistics.median(r["cpu"] for r in runs),
               "rss_gb": max(r["rss_gb"] for r in runs), "load": statistics.mean(r["load"] for r in runs),
               "overall": runs[0]["scan"]["overall"], "stages": runs[0]["scan"].get("stage_seconds", {})}
        rows.append(row)
        base = CASES[name][1]
        ratio = f"{row['wall'] / base:.3f} of DTUeval-python's {base:.0f} s" if base else "no baseline"
        ok_t = "" if base is None else ("meets" if row["wall"] <= TARGET_RATIO * base else "MISSES")
        mem_t = MEMORY_TARGET_GB.get(name)
        ok_m = "" if mem_t is None else (f", memory {'meets' if row['rss_gb'] <= mem_t else 'MISSES'} <= {mem_t} GB")
        print(f"{name}: {row['points'] / 1e6:.2f} M points: wall {row['wall']:.2f} s (min {row['wall_min']:.2f}, "
              f"max {row['wall_max']:.2f}; {len(runs)} runs), CPU {row['cpu']:.1f} s, peak RSS {row['rss_gb']:.2f} GB, "
              f"load {row['load']:.1f}; {ratio}{f' ({ok_t} <= 1/4)' if ok_t else ''}{ok_m}; "
              f"overall {row['overall']:.6f} mm", flush=True)
        if row["stages"]:
            print("   stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in row["stages"].items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
