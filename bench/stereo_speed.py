"""MoCha-Stereo forward time and peak memory (issue 4).

Official V1.1 configuration (``configs/stereo/official_v1_1.yaml``), batch 1, fp32, test mode, REMP
included, 320x640 input, 16 iterations, 2 CPU threads. Baseline: the official code measured on a quiet
2-core machine, 8.25 s and ~1.9 GB peak RSS (``../shared/specs/mocha_stereo_official.md`` section 7).
Target: <= 0.6x that time with identical output (the output equality with the official code is what
``tests/test_stereo_fixture.py`` asserts; this script times the same code path).

Each repeat runs in a fresh process so that its peak RSS is its own. Besides wall time the script
reports the process's own CPU seconds and the CPU seconds that *other* processes used during the run
(from /proc/stat), so a contended run can be recognised and discarded, as the baseline's table does.

    python bench/stereo_speed.py [--size 320x640] [--iters 16] [--threads 2] [--repeat 3] [--flops]

``--flops`` counts the forward's floating-point work on the meta device (no timing, immune to load)
and the work the official code does on top of it that has no effect on the output (the 1/4 MCA
branch, the dense all-ones "high-pass" convolutions, mask features on iterations that are not
upsampled), which bounds what output-preserving savings can give.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE_S = 8.25
BASELINE_GB = 1.9
TARGET_RATIO = 0.6


def _cpu_jiffies() -> tuple[int, int]:
    with open("/proc/stat") as f:
        parts = [int(v) for v in f.readline().split()[1:]]
    idle = parts[3] + parts[4]
    return sum(parts) - idle, os.sysconf("SC_CLK_TCK")


def _run(args) -> None:
    import time

    import torch

    from mocha_mvs.config import load_config
    from mocha_mvs.stereo import MochaStereo, StereoConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_config(StereoConfig, ROOT / "configs" / "stereo" / "official_v1_1.yaml")
    model = MochaStereo(cfg).eval()
    h, w = args.h, args.w
    left = torch.rand(1, 3, h, w) * 255
    right = torch.rand(1, 3, h, w) * 255
    with torch.inference_mode():
        model(left, right, iters=1)  # warm-up (oneDNN primitive creation, allocator)
        busy0, hz = _cpu_jiffies()
        own0 = time.process_time()
        t0 = time.perf_counter()
        out = model(left, right, iters=args.iters).estimate
        wall = time.perf_counter() - t0
        own = time.process_time() - own0
        busy1, _ = _cpu_jiffies()
    print(json.dumps({"wall_s": wall, "own_cpu_s": own, "other_cpu_s": max(0.0, (busy1 - busy0) / hz - own),
                      "out_mean": float(out.mean())}))


def _flops(args) -> None:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from mocha_mvs.config import load_config
    from mocha_mvs.stereo import MochaStereo, StereoConfig

    cfg = load_config(StereoConfig, ROOT / "configs" / "stereo" / "official_v1_1.yaml")
    h, w = args.h, args.w
    with torch.device("meta"):
        model = MochaStereo(cfg).eval()
        left = torch.zeros(1, 3, h, w)
    counter = FlopCounterMode(display=False, depth=1)
    with torch.inference_mode(), counter:
        model(left, left, iters=args.iters)
    total = counter.get_total_flops() / 1e9
    parts = {k.split(".", 1)[1]: sum(v.values()) / 1e9 for k, v in counter.get_flop_counts().items()
             if k.count(".") == 1}
    h4, w4 = h // 4, w // 4
    c4, c8, c16 = 256, 192, 448  # MCA inputs per scale (V1.1 concatenates the views: 2C)
    dense_hp = sum(2 * (2 * c) ** 2 * 9 * (h4 * w4 // 4 ** i) for i, c in enumerate((c4, c8, c16)))
    quarter_mca = 2 * (2 * c4 * 4 * 9 + 4 * 27 * c4) * h4 * w4
    masks = (args.iters - 1) * 2 * 128 * 32 * 9 * h4 * w4
    extra = (dense_hp + quarter_mca + masks) / 1e9
    print(f"forward {h}x{w}, {args.iters} iters: {total:.1f} GFLOP; " +
          ", ".join(f"{k} {v:.1f}" for k, v in sorted(parts.items(), key=lambda kv: -kv[1])[:6]))
    print(f"official extra work without effect: {extra:.1f} GFLOP (dense high-pass {dense_hp / 1e9:.1f}, "
          f"1/4 MCA {quarter_mca / 1e9:.1f}, unused mask features {masks / 1e9:.1f}) -> ours is "
          f"{total / (total + extra):.3f}x the official work")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="320x640", help="HxW")
    p.add_argument("--iters", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--flops", action="store_true", help="count the work instead of timing it")
    p.add_argument("--_run", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    args.h, args.w = (int(v) for v in args.size.lower().split("x"))
    if args._run:
        _run(args)
        return 0
    if args.flops:
        _flops(args)
        return 0
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"MoCha-Stereo official V1.1, {args.h}x{args.w}, {args.iters} iters, {args.threads} threads, fp32; "
          f"load average before: {' '.join(load)}")
    runs = []
    for i in range(args.repeat):
        cmd = [sys.executable, __file__, "--_run", "--size", args.size, "--iters", str(args.iters),
               "--threads", str(args.threads)]
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        r = json.loads(res.stdout.strip().splitlines()[-1])
        # ru_maxrss of children is the max over all children so far; a repeat only raises it if it is larger.
        r["peak_rss_gb"] = max(peak_kb, before) / 1024 ** 2
        runs.append(r)
        print(f"  run {i + 1}: {r['wall_s']:.2f} s wall, {r['own_cpu_s']:.1f} own CPU-s, "
              f"{r['other_cpu_s']:.1f} other processes' CPU-s, peak RSS <= {r['peak_rss_gb']:.2f} GB")
    quiet = [r for r in runs if r["other_cpu_s"] < 0.1 * r["own_cpu_s"]]
    best = sorted(r["wall_s"] for r in (quiet or runs))
    med = best[len(best) // 2]
    peak = max(r["peak_rss_gb"] for r in runs)
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"median wall {med:.2f} s ({'quiet runs' if quiet else 'ALL RUNS CONTENDED: not a valid figure'}) "
          f"= {med / BASELINE_S:.2f}x the official {BASELINE_S} s (target <= {TARGET_RATIO}x); "
          f"peak RSS {peak:.2f} GB = {peak / BASELINE_GB:.2f}x the official {BASELINE_GB} GB; "
          f"load average after: {' '.join(load)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
