"""Fusion speed and peak memory on a DTU-sized synthetic scan (issue 6).

49 depth maps of 1600x1152 (plus confidence maps and JPEG images) of the analytic sphere-and-plane
scene, rendered for the real DTU scan 24 cameras (../shared/data/dtu_scan24/cams_full, K resized to
1600x1152 as IGEV-MVS does) with the real pair.txt, 0.1 % depth noise and 2 % outliers. Each mode runs
in a fresh process (so its peak RSS is its own) through the same calls as ``mocha fuse``: read inputs,
fuse, write the PLY. Targets (2 CPU threads): dynamic <= 30 s, normal <= 10 s per scan, peak <= 4 GB.

    python bench/fusion_speed.py [--modes normal dynamic igev] [--threads 2] [--views 49] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DTU = SHARED / "data" / "dtu_scan24"
TARGET_S = {"normal": 10.0, "dynamic": 30.0}
TARGET_GB = 4.0


def make_scan(root: Path, num_views: int, width: int, height: int, seed: int = 0, dtu: Path = DTU) -> None:
    """Write ``root/scan`` (cams, JPEG images, pair.txt) and ``root/depths`` (depth and confidence maps) of
    the analytic scene for the first ``num_views`` reference views of ``dtu``'s pair.txt."""
    from mocha_core.geometry import scale_intrinsics
    from mocha_mvs.fusion.analytic_scene import render_depth, scene_for_cameras
    from mocha_mvs.io.cams import CamFile, read_cam, write_cam
    from mocha_mvs.io.images import write_image
    from mocha_mvs.io.pairs import ViewPairs, read_pair, write_pair
    from mocha_mvs.io.pfm import write_pfm

    rng = np.random.default_rng(seed)
    pairs = read_pair(dtu / "pair.txt")
    views = pairs.refs[:num_views]
    cams = {v: read_cam(dtu / "cams_full" / f"{v:08d}_cam.txt") for v in pairs.refs}
    scene = scene_for_cameras([c.cam_T_world for c in cams.values()])
    for v in views:
        K = scale_intrinsics(cams[v].K, width / 1600, height / 1200)
        write_cam(root / "scan" / "cams" / f"{v:08d}_cam.txt", CamFile(K=K, cam_T_world=cams[v].cam_T_world))
        depth = render_depth(scene, K, cams[v].cam_T_world, height, width).astype(np.float32)
        shade = (255 * (depth - 500) / 500).clip(0, 255).astype(np.uint8)
        write_image(root / "scan" / "images" / f"{v:08d}.jpg", np.stack([shade, 255 - shade, shade // 2], -1))
        depth *= 1 + 0.001 * rng.standard_normal(depth.shape, dtype=np.float32)
        bad = rng.random(depth.shape) < 0.02
        depth[bad] *= rng.uniform(0.8, 1.2, size=int(bad.sum())).astype(np.float32)
        write_pfm(root / "depths" / "depth_est" / f"{v:08d}.pfm", depth)
        write_pfm(root / "depths" / "confidence" / f"{v:08d}.pfm",
                  rng.uniform(0.0, 1.0, size=depth.shape).astype(np.float32) ** 0.25)
    keep = set(views)
    write_pair(root / "scan" / "pair.txt", ViewPairs(refs=list(views),
                                                    sources=[[s for s in pairs.sources_of(v) if s in keep]
                                                             for v in views]))


def run_one(root: Path, mode: str, threads: int, device: str) -> dict:
    import torch

    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import fuse_scan
    from mocha_mvs.fusion.inputs import open_inputs
    from mocha_mvs.io.ply import write_ply

    torch.set_num_threads(threads)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_at_start = usage.ru_utime + usage.ru_stime
    start = time.perf_counter()
    inputs = open_inputs(root / "scan", root / "depths")
    result = fuse_scan(inputs, FusionConfig(mode=mode), device=device)
    fused = time.perf_counter()
    write_ply(root / f"{mode}.ply", result.xyz, rgb=result.rgb)
    end = time.perf_counter()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return dict(mode=mode, seconds=end - start, fuse_seconds=fused - start, write_seconds=end - fused,
                cpu_seconds=usage.ru_utime + usage.ru_stime - cpu_at_start, points=len(result),
                peak_gb=usage.ru_maxrss / 2**20, t=result.t)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", nargs="+", default=["normal", "dynamic"], choices=["normal", "dynamic", "igev"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--views", type=int, default=49)
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1152)
    p.add_argument("--repeat", type=int, default=1, help="runs per mode; the median is reported")
    p.add_argument("--device", default="cpu")
    p.add_argument("--workdir", default=None, help="reuse/keep the generated scan here")
    p.add_argument("--_run", nargs=2, metavar=("DIR", "MODE"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._run:
        print(json.dumps(run_one(Path(args._run[0]), args._run[1], args.threads, args.device)))
        return 0
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        root = Path(args.workdir) if args.workdir else Path(tmp)
        if not (root / "scan" / "pair.txt").exists():
            t0 = time.perf_counter()
            make_scan(root, args.views, args.width, args.height)
            print(f"generated {args.views} views of {args.width}x{args.height} in {time.perf_counter() - t0:.0f} s")
        print(f"load average before: {os.getloadavg()[0]:.2f} (1 min), threads {args.threads}, device {args.device}")
        for mode in args.modes:
            runs = []
            for _ in range(args.repeat):
                out = subprocess.run([sys.executable, __file__, "--_run", str(root), mode, "--threads",
                                      str(args.threads), "--device", args.device],
                                     capture_output=True, text=True, check=True)
                runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = sorted(runs, key=lambda x: x["seconds"])[len(runs) // 2]
            target = TARGET_S.get(mode)
            ratio = f"{r['seconds'] / target:.2f}x of the {target:.0f} s target" if target else "no target"
            # CPU seconds are what a loaded machine distorts least: on a quiet one, wall ~ CPU / threads.
            print(f"{mode:8s} {r['seconds']:6.1f} s per scan ({ratio}; fuse {r['fuse_seconds']:.1f} s, "
                  f"PLY {r['write_seconds']:.1f} s; CPU {r['cpu_seconds']:.1f} s = "
                  f"{r['cpu_seconds'] / args.threads:.1f} s per thread), {r['points'] / 1e6:.2f} M points, peak RSS "
                  f"{r['peak_gb']:.2f} GB ({r['peak_gb'] / TARGET_GB:.2f}x of {TARGET_GB:.0f} GB)"
                  + ("" if r["t"] is None else f", t = {r['t']:.3f}"))
        print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
