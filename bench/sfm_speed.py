"""Benchmark of issue 15: ``mocha sfm`` and ``mocha reconstruct`` on the 49 quarter-resolution DTU images.

Targets on 2 CPU cores: ``mocha sfm`` <= 30 s, ``mocha reconstruct`` (bundled ``mvs-tiny-synth``)
end to end <= 5 minutes. Each command runs as a fresh process (``python -m mocha_mvs ...``, so imports
count as a user sees them) on a copy of ``../shared/data/dtu_scan24/quarter/images`` in a temporary
folder. Printed: wall time, the ratio to the target, the stage times the command reported, the 1-minute
load before the run, and the quality of the SfM cameras: registered views, and after a similarity
alignment to the DTU cameras the median rotation error (deg) and centre error (mm, % of the rig radius).

Both commands get ``--single-camera`` (the 49 images come from one camera; ``--auto-cameras`` runs
COLMAP's default of one camera per image instead).

Run: ``python bench/sfm_speed.py [--reconstruct] [--mesh] [--threads 2] [--auto-cameras] [--views 0,1,2,...]``
(``--views``: a subset, for trying the script; the targets are for all 49).

``--determinism N`` (issue 30) instead runs ``mocha sfm`` N times each way, interleaved (default, then
``--fast-nondeterministic``), and prints each way's median, range and stage medians, and how many
distinct ``sparse/`` models each way made (a SHA-256 over its files): the cost of determinism.
``--registration`` runs ``mocha sfm`` on the 49 images and on 16 of them (every third view) with
automatic cameras, ``--single-camera``, other camera models and the sequential matcher, and prints the
photos registered and the camera errors of each.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mocha_mvs.errors import MochaInputError
from mocha_mvs.evaluation.alignment import rig_errors
from mocha_mvs.io.cams import read_cam
from mocha_mvs.io.scan import find_scan

DTU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dtu_scan24"
SFM_TARGET_S = 30.0
RECONSTRUCT_TARGET_S = 300.0


def _quality(scan_dir: str) -> str:
    scan = find_scan(scan_dir)
    with open(os.path.join(scan_dir, "views.txt")) as f:
        names = [ln.split()[3] for ln in f if not ln.startswith("#")]
    est = np.array([scan.camera(v).cam_T_world for v in scan.view_ids])
    ref = np.array([read_cam(DTU / "quarter" / "cams" / f"{int(Path(n).stem):08d}_cam.txt").cam_T_world
                    for n in names])
    err = rig_errors(est, ref)
    return (f"{len(scan.view_ids)} views registered; vs DTU after a similarity: median rotation "
            f"{err.median_rotation_deg:.3f} deg, median centre {err.median_centre:.2f} mm "
            f"({100 * err.median_centre_relative:.2f} % of the {err.rig_radius:.0f} mm rig radius)")


def _run(cmd: list[str], what: str, target: float) -> str:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"{what} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    stages = re.findall(r"^sfm: (\w+)\s+([\d.]+) s", proc.stdout, flags=re.M)
    print(f"{what}: {wall:.1f} s wall (load before {load:.2f}), ratio to the {target:.0f} s target "
          f"{wall / target:.2f}; sfm stages (s): {', '.join(f'{k} {v}' for k, v in stages) or '-'}")
    return proc.stdout


def _sparse_hash(sparse: str) -> str:
    h = hashlib.sha256()
    for name in sorted(os.listdir(sparse)):
        with open(os.path.join(sparse, name), "rb") as f:
            h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()[:12]


def _determinism(photos: str, tmp: str, rounds: int, common: list[str]) -> None:
    ways = {"deterministic (default)": [], "--fast-nondeterministic": ["--fast-nondeterministic"]}
    walls: dict[str, list[float]] = {w: [] for w in ways}
    stages: dict[str, dict[str, list[float]]] = {w: {} for w in ways}
    hashes: dict[str, set[str]] = {w: set() for w in ways}
    registered: dict[str, set[str]] = {w: set() for w in ways}
    loads = []
    for r in range(rounds):
        for way, extra in ways.items():
            out = os.path.join(tmp, f"det_{r}_{len(extra)}")
            loads.append(os.getloadavg()[0])
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "mocha_mvs", "sfm", photos, out, *common, *extra],
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode:
                sys.exit(f"mocha sfm {' '.join(extra)} failed ({proc.returncode}):\n{proc.stderr}")
            walls[way].append(wall)
            for k, v in re.findall(r"^sfm: (\w+)\s+([\d.]+) s", proc.stdout, flags=re.M):
                stages[way].setdefault(k, []).append(float(v))
            registered[way].add(re.search(r"^sfm: (\d+ of \d+) images registered", proc.stdout, flags=re.M)[1])
            hashes[way].add(_sparse_hash(os.path.join(out, "sparse")))
            shutil.rmtree(out)
    print(f"{rounds} interleaved rounds, 1-minute load before each run: median {np.median(loads):.2f}, "
          f"range {min(loads):.2f}-{max(loads):.2f}")
    base = float(np.median(walls["--fast-nondeterministic"]))
    for way in ways:
        w = walls[way]
        st = ", ".join(f"{k} {np.median(v):.1f}" for k, v in stages[way].items())
        print(f"{way}: median {np.median(w):.1f} s (range {min(w):.1f}-{max(w):.1f}), {np.median(w) / base:.2f}x "
              f"the fast way; stage medians (s): {st}; registered {'/'.join(sorted(registered[way]))}; "
              f"{len(hashes[way])} distinct sparse/ model(s) in {rounds} runs")


_VARIANTS = {
    "automatic cameras, SIMPLE_RADIAL, exhaustive": [],
    "--single-camera": ["--single-camera"],
    "--single-camera --camera-model PINHOLE": ["--single-camera", "--camera-model", "PINHOLE"],
    "--single-camera --camera-model OPENCV": ["--single-camera", "--camera-model", "OPENCV"],
    "--single-camera --matcher sequential": ["--single-camera", "--matcher", "sequential"],
}


def _registration(tmp: str, common: list[str]) -> None:
    for label, views in (("49 views", list(range(49))), ("16 views (every third)", list(range(0, 48, 3)))):
        photos = os.path.join(tmp, f"photos_{len(views)}")
        os.makedirs(photos)
        for v in views:
            shutil.copy(DTU / "quarter" / "images" / f"{v:08d}.png", photos)
        for name, extra in _VARIANTS.items():
            out = os.path.join(tmp, "reg")
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "mocha_mvs", "sfm", photos, out, *common, *extra],
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode:
                print(f"{label}, {name}: failed: {proc.stderr.strip()}")
                continue
            reg = re.search(r"^sfm: (\d+ of \d+) images registered", proc.stdout, flags=re.M)[1]
            retry = re.search(r"^sfm: retry\s+(.*)$", proc.stdout, flags=re.M)
            try:
                quality = _quality(os.path.join(out, "scan"))
            except MochaInputError as e:  # fewer than 3 cameras: no similarity
                quality = str(e)
            print(f"{label}, {name}: {reg} registered, {wall:.1f} s; retry: {retry[1] if retry else 'not needed'}; "
                  f"{quality}")
            shutil.rmtree(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reconstruct", action="store_true", help="also time mocha reconstruct end to end")
    ap.add_argument("--mesh", action="store_true", help="mocha reconstruct --mesh")
    ap.add_argument("--threads", type=int, default=None, help="--threads of both commands (default: all)")
    ap.add_argument("--auto-cameras", action="store_true",
                    help="COLMAP's automatic camera per image instead of --single-camera (DTU has one camera)")
    ap.add_argument("--views", default=None, help="comma-separated DTU view ids (default: all 49)")
    ap.add_argument("--determinism", type=int, default=0, metavar="N",
                    help="time N interleaved runs of mocha sfm with and without --fast-nondeterministic")
    ap.add_argument("--registration", action="store_true",
                    help="registered photos per camera mode, model and matcher, on 49 and 16 views")
    a = ap.parse_args()
    views = [int(v) for v in a.views.split(",")] if a.views else list(range(49))
    common = ["--threads", str(a.threads)] if a.threads else []
    if a.registration:
        with tempfile.TemporaryDirectory(prefix="sfm_bench_") as tmp:
            _registration(tmp, common)
        return
    common += [] if a.auto_cameras else ["--single-camera"]
    with tempfile.TemporaryDirectory(prefix="sfm_bench_") as tmp:
        photos = os.path.join(tmp, "photos")
        os.makedirs(photos)
        for v in views:
            shutil.copy(DTU / "quarter" / "images" / f"{v:08d}.png", photos)
        if a.determinism:
            _determinism(photos, tmp, a.determinism, common)
            return
        out = os.path.join(tmp, "sfm")
        stdout = _run([sys.executable, "-m", "mocha_mvs", "sfm", photos, out, *common],
                      f"mocha sfm ({len(views)} images 400x300)", SFM_TARGET_S)
        print(stdout.strip().splitlines()[-1])
        print(_quality(os.path.join(out, "scan")))
        if a.reconstruct:
            out = os.path.join(tmp, "reconstruct")
            stdout = _run([sys.executable, "-m", "mocha_mvs", "reconstruct", photos, out, "--no-progress", *common,
                           *(["--mesh"] if a.mesh else [])],
                          f"mocha reconstruct ({len(views)} images, mvs-tiny-synth{', --mesh' if a.mesh else ''})",
                          RECONSTRUCT_TARGET_S)
            print("\n".join(ln for ln in stdout.strip().splitlines() if ln.startswith(("reconstruct:", "mesh:"))))


if __name__ == "__main__":
    main()
