"""Benchmark of issue 3: one 49-view scan at 400x300 (all layouts, no stereo) against the 30 s target.

Prints the median wall time of 3 runs (each into a fresh temporary folder), the ratio to the target
and the machine load. Run: ``python bench/synth_speed.py [--size 400x300] [--runs 3] [--workers 2]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

from mocha_mvs.data.synthetic import generate_scan

TARGET_S = 30.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", default="400x300")
    ap.add_argument("--views", type=int, default=49)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--stereo", action="store_true")
    a = ap.parse_args()
    size = tuple(int(v) for v in a.size.split("x"))
    times, cpu = [], []
    for k in range(a.runs):
        out = tempfile.mkdtemp(prefix="synth_bench_")
        try:
            load = os.getloadavg()[0]
            t0, c0 = time.perf_counter(), time.process_time()
            s = generate_scan(out, 1, size=size, num_views=a.views, seed=k, stereo=a.stereo, workers=a.workers)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            print(f"run {k}: {times[-1]:.2f} s wall, {cpu[-1]:.2f} s CPU (all threads; load before {load:.2f}), "
                  f"{s.stl_points} STL points, objects {', '.join(s.objects[1:])}")
        finally:
            shutil.rmtree(out, ignore_errors=True)
    med = statistics.median(times)
    print(f"synth {a.views} views {a.size}{' +stereo' if a.stereo else ''}, {a.workers} workers: median {med:.2f} s "
          f"over {a.runs} runs (median CPU {statistics.median(cpu):.2f} s); target {TARGET_S:.0f} s, "
          f"ratio {med / TARGET_S:.2f} (<= 1 meets the target); "
          f"cpus {os.cpu_count()}, load now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
