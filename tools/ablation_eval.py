"""Evaluate the synthetic MVS ablation runs (tools/ablation.sh) on held-out synthetic scans.

For each run's final checkpoint and each held-out scan: ``mocha mvs`` on every view (5 views per depth
map, the checkpoint's iterations), depth error against the GT depth, ``mocha fuse`` (dynamic, no
confidence filter, as ``mocha demo``), and the DTU evaluation against the synthetic STL. Prints a
markdown table (means over the scans) and writes OUT/results.json with every per-scan figure; runs
already in OUT/results.json are kept (so runs can be evaluated as they finish) unless named again.

    python tools/ablation_eval.py --runs runs/ablation --heldout runs/ablation/heldout \\
        --names igev_s9 igev_s10 mca_s9 mca_s10 --out runs/ablation/results
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

import numpy as np


def final_checkpoint(run: Path) -> tuple[Path, int]:
    """The highest-step checkpoint of a run (the one the schedule ends on)."""
    steps = sorted((int(m.group(1)), p) for p in (run / "checkpoints").glob("step_*")
                   if (m := re.fullmatch(r"step_(\d+)", p.name)))
    if not steps:
        raise SystemExit(f"{run}/checkpoints: no step_* checkpoint")
    step, path = steps[-1]
    return path / "model.safetensors", step


def last_validation(run: Path) -> dict:
    vals = [json.loads(line) for line in open(run / "metrics.jsonl") if '"val"' in line]
    return vals[-1] if vals else {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", required=True, type=Path)
    ap.add_argument("--heldout", required=True, type=Path, help="mocha synth output with the held-out scans")
    ap.add_argument("--names", nargs="*", default=[], help="run folders under --runs (final checkpoint each)")
    ap.add_argument("--weights", nargs="*", default=[], metavar="NAME=CHECKPOINT",
                    help="other checkpoints or bundled names to evaluate the same way (e.g. bundled=mvs-tiny-synth)")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import torch

    from mocha_mvs.api import load_model
    from mocha_mvs.demo import depth_errors
    from mocha_mvs.evaluation.dtu import evaluate_ply, load_dtu_ground_truth
    from mocha_mvs.fusion import FusionConfig, console_log, fuse_to_ply
    from mocha_mvs.inference import run_mvs
    from mocha_mvs.io.atomic import atomic_open
    from mocha_mvs.io.pfm import read_pfm

    torch.set_num_threads(args.threads)
    scans = sorted(int(p.name[4:]) for p in args.heldout.glob("scan[0-9]*") if (p / "images").is_dir())
    previous = args.out / "results.json"
    results: dict[str, dict] = json.load(open(previous))["runs"] if previous.is_file() else {}
    from mocha_mvs import zoo

    jobs = [(name, *final_checkpoint(args.runs / name), args.runs / name) for name in args.names]
    jobs += [(n, Path(zoo.resolve(w)), None, None) for n, w in (item.split("=", 1) for item in args.weights)]
    for name, weights, step, run in jobs:
        model = load_model(weights, expect_head="mocha_mvs")
        params = sum(p.numel() for p in model.parameters())
        cfg = model.config
        per_scan = []
        for scan in scans:
            scan_dir = args.heldout / f"scan{scan}"
            mvs_dir = args.out / name / f"scan{scan}"
            t0 = time.perf_counter()
            run_mvs(model, scan_dir, mvs_dir, views=args.views)
            t_mvs = time.perf_counter() - t0
            ids = sorted(int(p.stem) for p in (mvs_dir / "depth_est").glob("*.pfm"))
            pred = [read_pfm(mvs_dir / "depth_est" / f"{v:08d}.pfm") for v in ids]
            gt = [read_pfm(args.heldout / "Depths_raw" / f"scan{scan}" / f"depth_map_{v:04d}.pfm") for v in ids]
            depth = depth_errors(pred, gt)
            ply = args.out / name / f"mocha{scan:03d}_l3.ply"
            fuse_to_ply(scan_dir, mvs_dir, ply, config=FusionConfig(conf_thresh=0.0), log=console_log(quiet=True))
            res = evaluate_ply(ply, load_dtu_ground_truth(args.heldout, scan), seed=0)
            per_scan.append({"scan": scan, **depth, "acc": res.acc, "comp": res.comp, "overall": res.overall,
                             "points": res.n_in, "mvs_s": t_mvs})
            print(f"{name} scan{scan}: |err| {depth['abs_err_mm']:.2f} mm, <2 mm {depth['pct_2mm']:.1f} %, "
                  f"acc {res.acc:.3f} comp {res.comp:.3f} overall {res.overall:.3f} mm, {res.n_in} points", flush=True)
        mean = {k: float(np.mean([r[k] for r in per_scan])) for k in per_scan[0] if k != "scan"}
        results[name] = {"checkpoint": str(weights), "step": step, "params": params,
                         "switches": {"mca": cfg.mca, "camp_volume": cfg.camp_volume, "remp": cfg.remp,
                                      "update": cfg.update},
                         "validation": last_validation(run).get("val", {}) if run else {},
                         "mean": mean, "scans": per_scan}

    os.makedirs(args.out, exist_ok=True)
    with atomic_open(args.out / "results.json", "w") as f:
        json.dump({"heldout_scans": scans, "views": args.views, "runs": results}, f, indent=1)
    print(f"\nheld-out scans {scans} ({args.heldout}), means over scans:\n")
    print("| run | mca | camp_volume | remp | update | params | val median (mm) | depth median (mm) | depth mean (mm) "
          "| < 2 mm (%) | < 4 mm (%) | acc (mm) | comp (mm) | overall (mm) | points |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in sorted(results.items(), key=lambda kv: _order(kv[0])):
        s, m = r["switches"], r["mean"]
        val = r["validation"].get("median_err_mm", float("nan"))
        print(f"| {name} | {s['mca']} | {s['camp_volume']} | {s['remp']} | {s['update']} | {r['params'] / 1e6:.3f} M "
              f"| {val:.2f} | {m['median_err_mm']:.2f} | {m['abs_err_mm']:.2f} | {m['pct_2mm']:.1f} "
              f"| {m['pct_4mm']:.1f} | {m['acc']:.3f} | {m['comp']:.3f} | {m['overall']:.3f} | {m['points']:.0f} |")
    rows = seed_rows(results)
    if rows:
        print("\nper row: mean over its seeds, ± half the spread (max - min) between them\n")
        print("| row | seeds | depth median (mm) | < 4 mm (%) | overall (mm) |")
        print("|---|---|---|---|---|")
        for row, stats in rows.items():
            cells = " | ".join(f"{mean:.2f} ± {spread / 2:.2f}" for mean, spread in
                               (stats[k] for k in ("median_err_mm", "pct_4mm", "overall")))
            print(f"| {row} | {stats['seeds']} | {cells} |")


ROWS = ["igev", "mca", "mccv", "remp"]  # the ablation's rows in table order; anything else after them


def _order(name: str) -> tuple[int, str]:
    row = name.rsplit("_s", 1)[0]
    return (ROWS.index(row) if row in ROWS else len(ROWS), name)


def seed_rows(results: dict[str, dict]) -> dict[str, dict]:
    """Group runs named ``ROW_sSEED`` by row: per metric, (mean over the seeds, max - min).

    >>> r = {"igev_s9": {"mean": {"overall": 2.0}}, "igev_s10": {"mean": {"overall": 3.0}},
    ...      "bundled": {"mean": {"overall": 1.0}}}
    >>> seed_rows(r)
    {'igev': {'seeds': 2, 'overall': (2.5, 1.0)}}
    """
    groups: dict[str, list[dict]] = {}
    for name, r in sorted(results.items(), key=lambda kv: _order(kv[0])):
        row, _, seed = name.rpartition("_s")
        if row and seed.isdigit():
            groups.setdefault(row, []).append(r["mean"])
    out = {}
    for row, means in groups.items():
        out[row] = {"seeds": len(means)}
        for k in means[0]:
            v = [m[k] for m in means]
            out[row][k] = (float(np.mean(v)), float(np.max(v) - np.min(v)))
    return out

if __name__ == "__main__":
    main()
