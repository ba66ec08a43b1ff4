"""Benchmark of issue 9: ``mocha demo`` and ``mocha demo --stereo`` against the 5-minute target.

Runs each as a fresh process (``python -m mocha_mvs demo ...``, so import time counts as a user sees
it) into a temporary folder, ``--runs`` times, and prints the median wall time, the ratio to the
300 s target, the demo's own stage times and the 1-minute load before each run.
Run: ``python bench/demo_speed.py [--runs 1] [--stereo]``.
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

TARGET_S = 300.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--stereo", action="store_true", help="time mocha demo --stereo instead")
    a = ap.parse_args()
    times = []
    for k in range(a.runs):
        with tempfile.TemporaryDirectory(prefix="demo_bench_") as tmp:
            out = os.path.join(tmp, "demo")
            cmd = [sys.executable, "-m", "mocha_mvs", "demo", "--out", out] + (["--stereo"] if a.stereo else [])
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            times.append(time.perf_counter() - t0)
            if proc.returncode:
                sys.exit(f"run {k} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
            stages = ""
            if not a.stereo:
                doc = json.load(open(os.path.join(out, "demo.json")))
                stages = ", ".join(f"{s} {v:.1f}" for s, v in doc["seconds"].items())
                stages += f"; overall {doc['overall']:.3f} mm"
            print(f"run {k}: {times[-1]:.1f} s wall (load before {load:.2f}); stages (s): {stages or '-'}")
            print(proc.stdout.strip())
    med = statistics.median(times)
    what = "mocha demo --stereo" if a.stereo else "mocha demo"
    print(f"{what}: median {med:.1f} s over {len(times)} run(s); ratio to the {TARGET_S:.0f} s target "
          f"{med / TARGET_S:.2f}; load now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
