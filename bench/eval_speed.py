#!/usr/bin/env python3
"""Benchmark ``mocha eval-dtu`` on the synthetic DTU cases, beside DTUeval-python when its checkout is given.

Builds the cases with ``../shared/reference/dtu_eval/make_case.py`` into a cache folder (once):

* ``2m``: the default case, a 2.08 M-point reconstruction (``--no_thin``; the reconstruction is the
  same as with the thin variant);
* ``8m``: ``--recon_scale 4 --no_thin``, 8.30 M points;
* ``30m`` (only with ``--with-30m``; not for CI): ``--recon_scale 14.4 --no_thin``, about 30 M points;
* ``tiny`` (only when named): ``--scale 0.05 --no_thin``, about 0.1 M points, to smoke-test the script.

Each run is a fresh ``python -m mocha_mvs eval-dtu`` process (interpreter start, imports, PLY and
ground-truth reading included, as ``/usr/bin/time`` would see it); its wall time, CPU time and peak RSS
(``wait4``) are recorded. It prints the median over ``--repeats`` runs and the 1-minute load average
before and after, because shared machines are noisy: compare the CPU seconds when the load is high.

Side by side: ``--dtueval DIR`` (a checkout of jzhangbs/DTUeval-python) runs its unmodified
``eval.py --mode pcd`` on the same case, scan and ground truth, each run a fresh process under
``--python`` (default: this interpreter; it needs numpy, scipy, scikit-learn, open3d, tqdm),
interleaved with ours (ours, DTUeval-python, ours, ...). Ours runs under ``--ours-python``, which
defaults to ``--python`` (the project is imported from this tree through PYTHONPATH). It prints both
medians, the ratio ours/DTUeval-python of wall time, CPU time and peak RSS, and both results (acc / comp /
overall) with their difference. Differences of about 1e-4 mm are expected: both reduce the cloud to 0.2 mm
in a random visiting order (ours seeded, DTUeval-python unseeded) and DTUeval-python counts a few points
just outside the mask box (``../shared/specs/dtu_evaluation.md`` sections 4 and 7). DTUeval-python always
writes its two error-coloured PLYs; ``--vis`` makes ours write its two as well, for the same output work.
Without the checkout it prints absolute figures only. The anchor interpreter: see ``bench/stereo_speed.py``.

Usage: ``python bench/eval_speed.py [--cache DIR] [--repeats 3] [--threads 2] [--with-30m]
[--dtueval DIR [--python PY] [--ours-python PY] [--vis]]``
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

import sidebyside as sbs

ROOT = Path(__file__).resolve().parents[1]
MAKE_CASE = ROOT.parent / "shared" / "reference" / "dtu_eval" / "make_case.py"
# name -> make_case.py arguments
CASES = {
    "2m": ["--no_thin"],
    "8m": ["--recon_scale", "4", "--no_thin"],
    "30m": ["--recon_scale", "14.4", "--no_thin"],
    "tiny": ["--scale", "0.05", "--no_thin"],
}
MEMORY_TARGET_GB = {"8m": 1.5, "30m": 8.0}
PLY = Path("Points") / "mvsnet" / "mvsnet001_l3.ply"


def build_case(cache: Path, name: str) -> Path:
    out = cache / f"case_{name}"
    if (out / "truth.json").is_file():
        return out
    args = CASES[name]
    print(f"building case {name} ({' '.join(args)}) in {out} ...", flush=True)
    t = time.perf_counter()
    subprocess.run([sys.executable, str(MAKE_CASE), "--out", str(out), *args], check=True, stdout=subprocess.DEVNULL)
    print(f"  built in {time.perf_counter() - t:.0f} s", flush=True)
    return out


def timed(cmd: list[str], cwd, env=None) -> tuple[dict, str]:
    """Run ``cmd`` as a fresh process: (wall s, CPU s, peak RSS GB, load at start), and its stdout."""
    load = sbs.load1()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=cwd, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4
        out.seek(0)
        err.seek(0)
        stdout = out.read().decode(errors="replace")
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd[:3])} failed:\n{err.read().decode(errors='replace')[-3000:]}")
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss_gb": usage.ru_maxrss * 1024 / 1e9,
            "load": load}, stdout


def run_once(case: Path, threads: int, python: str = sys.executable, vis: bool = False) -> dict:
    """One evaluation in a fresh process: wall s, CPU s, peak RSS GB, and its results.json."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [python, "-m", "mocha_mvs", "eval-dtu", "--pred", str(case / PLY), "--dtu-root", str(case),
               "--scans", "1", "--out", out, "--jobs", "1"]
        if threads:
            cmd += ["--threads", str(threads)]
        if vis:
            cmd += ["--vis"]
        r, _ = timed(cmd, cwd=ROOT, env=sbs.child_env(ROOT))
        r["scan"] = json.loads((Path(out) / "results.json").read_text())["scans"]["1"]
    return r


def run_dtueval(case: Path, checkout: Path, python: str) -> dict:
    """One run of DTUeval-python's eval.py (pcd mode, scan 1) in a fresh process; acc / comp / overall."""
    with tempfile.TemporaryDirectory() as vis:
        cmd = [python, str(checkout / "eval.py"), "--data", str(case / PLY), "--scan", "1", "--mode", "pcd",
               "--dataset_dir", str(case), "--vis_out_dir", vis]
        r, stdout = timed(cmd, cwd=vis, env=sbs.child_env(None))
    last = stdout.strip().splitlines()[-1].split()  # eval.py's last line: mean_d2s mean_s2d overall
    r["scan"] = dict(zip(("acc", "comp", "overall"), (float(v) for v in last[-3:])))
    return r


def _versions(python: str) -> str:
    code = ("import sys, numpy, scipy\nv = [f'numpy {numpy.__version__}', f'scipy {scipy.__version__}']\n"
            "for m in ('sklearn', 'open3d'):\n    try:\n        v.append(f'{m} {__import__(m).__version__}')\n"
            "    except ImportError:\n        pass\nprint(sys.executable + ' (' + ', '.join(v) + ')')")
    res = subprocess.run([python, "-c", code], capture_output=True, text=True, check=False)
    return res.stdout.strip() or f"{python} (versions unknown: {res.stderr.strip()[-200:]})"


def _summary(runs: list[dict]) -> dict:
    walls = [r["wall"] for r in runs]
    return {"wall": statistics.median(walls), "wall_min": min(walls), "wall_max": max(walls),
            "cpu": statistics.median(r["cpu"] for r in runs), "rss_gb": max(r["rss_gb"] for r in runs),
            "load": statistics.mean(r["load"] for r in runs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mocha-mvs" / "dtu-eval-bench"
    ap.add_argument("--cache", type=Path, default=default_cache, help=f"case folder (default: {default_cache})")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="--threads of eval-dtu (default: all CPUs)")
    ap.add_argument("--cases", nargs="+", default=["2m", "8m"], choices=sorted(CASES))
    ap.add_argument("--with-30m", action="store_true", help="also the 30 M-point case (one run; builds ~1.5 GB)")
    ap.add_argument("--dtueval", type=Path, default=None,
                    help="checkout of DTUeval-python: run its eval.py on the same cases, interleaved with ours")
    sbs.add_interpreter_args(ap, "DTUeval-python")
    ap.add_argument("--vis", action="store_true", help="ours writes its error-coloured PLYs too, as DTUeval-python")
    args = ap.parse_args()
    if args.dtueval is not None and not (args.dtueval / "eval.py").is_file():
        ap.error(f"--dtueval {args.dtueval}: no eval.py in it")
    ours_py = args.ours_python or args.python or sys.executable
    anchor_py = args.python or sys.executable
    names = list(args.cases) + (["30m"] if args.with_30m and "30m" not in args.cases else [])
    print(f"machine: {os.cpu_count()} CPUs, load average {sbs.load1():.2f} at start", flush=True)
    print(f"ours: {_versions(ours_py)}" + ("" if args.dtueval is None else
                                          f"\nDTUeval-python ({args.dtueval.resolve()}): {_versions(anchor_py)}"),
          flush=True)
    for name in names:
        case = build_case(args.cache, name)
        runs: dict[str, list[dict]] = {"ours": [], "DTUeval-python": []}
        for _ in range(1 if name == "30m" else args.repeats):
            runs["ours"].append(run_once(case, args.threads, ours_py, args.vis))
            if args.dtueval is not None:
                runs["DTUeval-python"].append(run_dtueval(case, args.dtueval.resolve(), anchor_py))
        ours = runs["ours"]
        row = _summary(ours)
        scan = ours[0]["scan"]
        mem_t = MEMORY_TARGET_GB.get(name)
        ok_m = "" if mem_t is None else f", memory {'meets' if row['rss_gb'] <= mem_t else 'MISSES'} <= {mem_t} GB"
        print(f"{name}: {scan['n_in'] / 1e6:.2f} M points: ours wall {row['wall']:.2f} s (min {row['wall_min']:.2f}, "
              f"max {row['wall_max']:.2f}; {len(ours)} runs), CPU {row['cpu']:.1f} s, peak RSS {row['rss_gb']:.2f} GB, "
              f"load {row['load']:.1f}{ok_m}; acc / comp / overall {scan['acc']:.6f} / {scan['comp']:.6f} / "
              f"{scan['overall']:.6f} mm", flush=True)
        if scan.get("stage_seconds"):
            print("   stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in scan["stage_seconds"].items()), flush=True)
        if args.dtueval is None:
            continue
        anchor = runs["DTUeval-python"]
        arow = _summary(anchor)
        print(f"   DTUeval-python: wall {arow['wall']:.2f} s (min {arow['wall_min']:.2f}, "
              f"max {arow['wall_max']:.2f}; {len(anchor)} runs), CPU {arow['cpu']:.1f} s, "
              f"peak RSS {arow['rss_gb']:.2f} GB, load {arow['load']:.1f}", flush=True)
        print(f"   ratio ours/DTUeval-python: wall {row['wall'] / arow['wall']:.3f}x, "
              f"CPU {row['cpu'] / arow['cpu']:.3f}x, peak RSS {row['rss_gb'] / arow['rss_gb']:.3f}x", flush=True)
        for i, (o, d) in enumerate(zip(ours, anchor)):
            o, d = o["scan"], d["scan"]
            print(f"   run {i + 1} results, ours vs DTUeval-python (mm): " + ", ".join(
                f"{k} {o[k]:.6f} vs {d[k]:.6f} ({o[k] - d[k]:+.2e})" for k in ("acc", "comp", "overall")), flush=True)
    print(f"load average at the end: {sbs.load1():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
