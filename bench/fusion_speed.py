"""Fusion speed, peak memory and the distance to the machine's limits (issues 6 and 16).

The scan: depth maps with confidences and JPEG images of the analytic sphere-and-plane scene, rendered
for the real DTU scan 24 cameras (../shared/data/dtu_scan24/cams_full, K resized as IGEV-MVS does) with
the real pair.txt (10 sources per view), 0.1 % depth noise and 2 % outliers; 49 views of 1600x1152 by
default. More than 49 views are the 49 cameras turned about the scene's axis by multiples of 5 degrees,
each turned copy keeping the pair list of its original. Each mode runs in a fresh process (so its peak
RSS is its own) through the calls of ``mocha fuse``: read inputs, fuse while the PLY streams to disk
(``fuse_scan(..., out=)``), finish the PLY. Both backends check in float32, ``mocha fuse``'s default.

Printed per mode, the median of ``--repeat`` runs of our default backend, beside the anchor timed in the
same run, interleaved: the torch path (the implementation before the numba kernels, and still the path
on CUDA). Beside each figure:

* its ratio to the target (2 CPU threads: normal <= 10 s, dynamic <= 15 s per scan, peak <= 3 GB);
* the memory-bandwidth bound: the bytes that must move (every depth map, confidence map and image
  read once, the PLY written once) over the ``numpy`` copy bandwidth measured in this run;
* the FMA bound: the round trips' arithmetic (``FMA_PER_CHECK`` per reference-source pixel pair)
  over the float32 FMA rate of ``torch.mm`` on the same threads, measured in this run;
* the gather bound (numba only): the bilinear samples alone, four loads at the round trips' real
  source positions, timed on three reference views as (projection + samples) - (projection) with the
  kernels' own row passes, and scaled to the scan's checks. No implementation that samples the source
  maps bilinearly at these positions can be faster than this on this machine.

``--ply`` also times writing a 40 M-point PLY (target <= 1.5 s) against the disk: the same bytes
written raw with one ``write`` and ``fsync``. ``--scaling`` runs normal mode on 10, 49 and 150 views of
1600x1152 and on 49 views of 400x300, 800x576 and 1600x1152 (the table in docs/BENCHMARKS.md).

    python bench/fusion_speed.py [--modes normal dynamic] [--threads 2] [--repeat 3] [--ply] [--scaling]
        [--workdir DIR]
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
TARGET_S = {"normal": 10.0, "dynamic": 15.0}
TARGET_GB = 3.0
PLY_TARGET_S = 1.5
PLY_POINTS = 40_000_000
# Per reference-source pixel pair: the forward product (9) and depth scaling (2), the bilinear weights
# and sum (8), the backward product (11), the errors and tests (~6), with a division counted as one.
FMA_PER_CHECK = 36
TURN_DEG = 5.0


def _turned(cam_T_world: np.ndarray, centre: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    """The camera turned by ``degrees`` about the line through ``centre`` along unit ``axis``."""
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k  # world rotation
    world = np.eye(4)
    world[:3, :3], world[:3, 3] = R, centre - R @ centre
    return cam_T_world @ np.linalg.inv(world)


def make_scan(root: Path, num_views: int, width: int, height: int, seed: int = 0, dtu: Path = DTU) -> None:
    """Write ``root/scan`` (cams, JPEG images, pair.txt) and ``root/depths`` (depth and confidence maps)."""
    from mocha_core.geometry import scale_intrinsics
    from mocha_mvs.fusion.analytic_scene import render_depth, scene_for_cameras
    from mocha_mvs.io.cams import CamFile, read_cam, write_cam
    from mocha_mvs.io.images import write_image
    from mocha_mvs.io.pairs import ViewPairs, read_pair, write_pair
    from mocha_mvs.io.pfm import write_pfm

    rng = np.random.default_rng(seed)
    pairs = read_pair(dtu / "pair.txt")
    cams = {v: read_cam(dtu / "cams_full" / f"{v:08d}_cam.txt") for v in pairs.refs}
    scene = scene_for_cameras([c.cam_T_world for c in cams.values()])
    n_dtu = len(pairs.refs)
    refs, sources = [], []
    for k in range(num_views):
        group, v = divmod(k, n_dtu)
        group_views = min(n_dtu, num_views - group * n_dtu)
        keep = set(pairs.refs[:group_views])
        base = pairs.refs[v]
        view = group * 1000 + base
        # Groups turn by 0, +5, -5, +10, -10, ... degrees.
        turn = TURN_DEG * ((group + 1) // 2) * (1 if group % 2 else -1)
        cam_T_world = _turned(cams[base].cam_T_world, scene.center, -scene.plane_normal, turn)
        K = scale_intrinsics(cams[base].K, width / 1600, height / 1200)
        write_cam(root / "scan" / "cams" / f"{view:08d}_cam.txt", CamFile(K=K, cam_T_world=cam_T_world))
        depth = render_depth(scene, K, cam_T_world, height, width).astype(np.float32)
        shade = (255 * (depth - 500) / 500).clip(0, 255).astype(np.uint8)
        write_image(root / "scan" / "images" / f"{view:08d}.jpg", np.stack([shade, 255 - shade, shade // 2], -1))
        depth *= 1 + 0.001 * rng.standard_normal(depth.shape, dtype=np.float32)
        bad = rng.random(depth.shape) < 0.02
        depth[bad] *= rng.uniform(0.8, 1.2, size=int(bad.sum())).astype(np.float32)
        write_pfm(root / "depths" / "depth_est" / f"{view:08d}.pfm", depth)
        write_pfm(root / "depths" / "confidence" / f"{view:08d}.pfm",
                  rng.uniform(0.0, 1.0, size=depth.shape).astype(np.float32) ** 0.25)
        refs.append(view)
        sources.append([group * 1000 + s for s in pairs.sources_of(base) if s in keep])
    write_pair(root / "scan" / "pair.txt", ViewPairs(refs=refs, sources=sources))


def run_one(root: Path, mode: str, threads: int, device: str, backend: str) -> dict:
    import torch

    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import fuse_scan
    from mocha_mvs.fusion.inputs import open_inputs

    torch.set_num_threads(threads)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_at_start = usage.ru_utime + usage.ru_stime
    start = time.perf_counter()
    inputs = open_inputs(root / "scan", root / "depths")
    # As mocha fuse without post-processing: the PLY streams to disk during the checks.
    result = fuse_scan(inputs, FusionConfig(mode=mode), device=device, backend=backend, out=root / f"{mode}.ply")
    end = time.perf_counter()
    fused = end - result.finish_seconds
    usage = resource.getrusage(resource.RUSAGE_SELF)
    h, w = inputs.size
    checks = sum(len(s) for _, s in inputs.pairs) * h * w
    moved = (len(inputs.views) * h * w * 4 + len(inputs.pairs) * h * w * (4 + 3)  # depth; confidence, image
             + 15 * len(result))  # the PLY's records
    os.remove(root / f"{mode}.ply")
    return dict(mode=mode, backend=backend, seconds=end - start, fuse_seconds=fused - start,
                write_seconds=end - fused, cpu_seconds=usage.ru_utime + usage.ru_stime - cpu_at_start,
                points=len(result), peak_gb=_peak_gib(usage), t=result.t, checks=checks, bytes=moved)


def _peak_gib(usage) -> float:
    """This process's peak resident memory in GiB: VmHWM, the high-water mark of its own address space.

    Not ``ru_maxrss`` alone: Linux carries it across fork and exec, so a child of a parent holding
    1.4 GB reports at least 1.4 GB whatever it used itself.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return usage.ru_maxrss / 2**20


def _median_seconds(fn, runs: int = 5) -> float:
    """Median wall time of ``fn()`` over ``runs`` calls, after one untimed warm-up call."""
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def copy_bandwidth() -> float:
    """Bytes per second of ``np.copyto`` between two 256 MB arrays (read + write counted), median of 5."""
    a = np.random.default_rng(0).random(2**25)
    b = np.empty_like(a)
    return 2 * a.nbytes / _median_seconds(lambda: np.copyto(b, a))


def fma_rate(threads: int) -> float:
    """float32 FMAs per second of ``torch.mm`` (2048^2) on ``threads`` threads, median of 5."""
    import torch

    torch.set_num_threads(threads)
    a = torch.rand(2048, 2048, dtype=torch.float32)
    return 2048**3 / _median_seconds(lambda: torch.mm(a, a))


def gather_seconds_per_check(root: Path, threads: int) -> float | None:
    """Seconds per check of the bilinear samples alone (see the module docstring), or None without numba."""
    from mocha_mvs.fusion import cpu_path

    if not cpu_path.numba_available():
        return None
    import numba

    from mocha_mvs.fusion import kernels
    from mocha_mvs.fusion.inputs import open_inputs

    @numba.njit(parallel=True)
    def passes(depth, ref_slot, slots, fwd, threads, sample):
        height, width = depth.shape[1] - 2, depth.shape[2] - 2
        flat = depth.reshape(depth.shape[0], -1)
        total = np.zeros(threads)
        xs = np.arange(width).astype(fwd.dtype)
        for t in numba.prange(threads):
            u, v = np.empty(width, dtype=fwd.dtype), np.empty(width, dtype=fwd.dtype)
            taps = np.zeros((4, width), dtype=np.float32)
            corner, ok = np.empty(width, dtype=np.int32), np.empty(width, dtype=np.bool_)
            for s in range(slots.shape[0]):
                for y in range(t * height // threads, (t + 1) * height // threads):
                    row = depth[ref_slot, y + 1, 1:width + 1]
                    kernels._project_row(row, y, xs, fwd, s, width, height, width + 2, u, v, corner, ok)
                    if sample:
                        kernels._gather_row(flat[slots[s]], width + 2, corner, width, taps)
                    total[t] += taps[0, 0] + u[0]
        return total.sum()

    numba.set_num_threads(threads)
    inputs = open_inputs(root / "scan", root / "depths")
    pool = cpu_path.DepthPool(inputs, capacity=cpu_path.pool_capacity(inputs))
    reader = cpu_path._Reader(inputs, pool, confidence_thresh=None, images=False, dtype=np.float32)
    items = [reader(i) for i in range(min(3, len(inputs.pairs)))]
    times = {True: [], False: []}
    for rep in range(4):
        for sample in (True, False):
            t0 = time.perf_counter()
            for it in items:
                passes(pool.array, it["ref_slot"], it["slots"], it["fwd"], threads, sample)
            if rep:  # the first round compiles
                times[sample].append(time.perf_counter() - t0)
    checks = sum(len(it["slots"]) for it in items) * inputs.size[0] * inputs.size[1]
    return max(0.0, float(np.median(times[True]) - np.median(times[False]))) / checks


def ply_speed(workdir: Path, points: int) -> tuple[float, float]:
    """(seconds of write_points for ``points`` records, seconds of the same bytes raw with fsync)."""
    from mocha_mvs.io.ply import point_buffer, write_points

    buffer = point_buffer(points)
    rng = np.random.default_rng(0)
    buffer["xyz"] = rng.random((points, 3), dtype=np.float32)
    buffer["rgb"] = 7
    raw = workdir / "raw.bin"
    ours = workdir / "points.ply"
    runs = {"ours": [], "raw": []}
    for _ in range(3):
        t0 = time.perf_counter()
        write_points(ours, buffer)
        runs["ours"].append(time.perf_counter() - t0)
        os.remove(ours)
        t0 = time.perf_counter()
        with open(raw, "wb") as f:
            f.write(memoryview(buffer.view(np.uint8)))
            f.flush()
            os.fsync(f.fileno())
        runs["raw"].append(time.perf_counter() - t0)
        os.remove(raw)
    return float(np.median(runs["ours"])), float(np.median(runs["raw"]))


def _fresh(root: Path, mode: str, args, backend: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--_run", str(root), mode, "--threads", str(args.threads),
                          "--device", args.device, "--backend", backend], capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"{mode} ({backend}) failed:\n{out.stdout}\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _median(runs: list[dict]) -> dict:
    return sorted(runs, key=lambda x: x["seconds"])[len(runs) // 2]


def _line(r: dict, copy_bw: float, fmas: float, threads: int, gather: float | None) -> str:
    mem_s = r["bytes"] / copy_bw
    fma_s = r["checks"] * FMA_PER_CHECK / fmas
    gather_note = "" if gather is None else (f", gather {gather * r['checks']:.2f} s "
                                             f"({100 * gather * r['checks'] / r['seconds']:.0f} %)")
    return (f"{r['seconds']:6.1f} s (views {r['fuse_seconds']:.1f} + PLY finish {r['write_seconds']:.2f}; CPU "
            f"{r['cpu_seconds'] / threads:.1f} s per thread), {r['points'] / 1e6:.1f} M points, peak "
            f"{r['peak_gb']:.2f} GB; bounds: memory {mem_s:.2f} s ({100 * mem_s / r['seconds']:.0f} % of the time), "
            f"FMA {fma_s:.2f} s ({100 * fma_s / r['seconds']:.0f} %){gather_note}; "
            f"{1e9 * r['fuse_seconds'] / r['checks']:.1f} ns per check")


def _ensure_scan(root: Path, views: int, width: int, height: int) -> None:
    if not (root / "scan" / "pair.txt").exists():
        t0 = time.perf_counter()
        make_scan(root, views, width, height)
        print(f"generated {views} views of {width}x{height} in {time.perf_counter() - t0:.0f} s ({root})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", nargs="+", default=["normal", "dynamic"], choices=["normal", "dynamic", "igev"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--views", type=int, default=49)
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1152)
    p.add_argument("--repeat", type=int, default=3, help="runs per mode and backend, interleaved; medians reported")
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", default="auto", help="ours (default auto: numba where installed)")
    p.add_argument("--anchor", default="torch", help="the backend timed beside ours ('none': no anchor)")
    p.add_argument("--ply", action="store_true", help=f"also time writing {PLY_POINTS // 10**6} M points")
    p.add_argument("--scaling", action="store_true", help="the scaling table (normal mode, our backend)")
    p.add_argument("--workdir", default=None, help="reuse/keep the generated scans here")
    p.add_argument("--_run", nargs=2, metavar=("DIR", "MODE"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args._run:
        print(json.dumps(run_one(Path(args._run[0]), args._run[1], args.threads, args.device, args.backend)))
        return 0
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        base = Path(args.workdir) if args.workdir else Path(tmp)
        root = base / f"v{args.views}_{args.width}x{args.height}"
        _ensure_scan(root, args.views, args.width, args.height)
        print(f"load average before: {os.getloadavg()[0]:.2f} (1 min), threads {args.threads}, device {args.device}")
        copy_bw, fmas = copy_bandwidth(), fma_rate(args.threads)
        gather = gather_seconds_per_check(root, args.threads)
        gather_note = "" if gather is None else f"; bilinear samples alone {1e9 * gather:.2f} ns per check"
        print(f"machine: numpy copy {copy_bw / 1e9:.1f} GB/s; torch.mm float32 {fmas / 1e9:.1f} G FMA/s "
              f"({args.threads} threads){gather_note}")
        for mode in args.modes:
            runs: dict[str, list] = {"ours": [], "anchor": []}
            for _ in range(args.repeat):
                runs["ours"].append(_fresh(root, mode, args, args.backend))
                if args.anchor != "none":
                    runs["anchor"].append(_fresh(root, mode, args, args.anchor))
            r = _median(runs["ours"])
            target = TARGET_S.get(mode)
            verdict = (f"{r['seconds'] / target:.2f}x of the {target:.0f} s target: "
                       f"{'met' if r['seconds'] <= target else 'MISSED'}") if target else "no target"
            print(f"{mode:8s} {r['backend']:5s} {_line(r, copy_bw, fmas, args.threads, gather)}")
            t_note = "" if r["t"] is None else f"; t = {r['t']:.3f}"
            print(f"{'':8s} {verdict}; peak {r['peak_gb'] / TARGET_GB:.2f}x of {TARGET_GB:.0f} GB: "
                  f"{'met' if r['peak_gb'] <= TARGET_GB else 'MISSED'}{t_note}")
            if gather is not None:
                floor = gather * r["checks"]
                print(f"{'':8s} floor: the bilinear samples alone = {floor:.1f} s "
                      f"({floor / target:.2f}x of the target)" if target else "")
            if runs["anchor"]:
                a = _median(runs["anchor"])
                print(f"{'':8s} anchor {a['backend']}: {_line(a, copy_bw, fmas, args.threads, gather)}")
                print(f"{'':8s} ours / anchor: {r['seconds'] / a['seconds']:.2f} (fuse "
                      f"{r['fuse_seconds'] / a['fuse_seconds']:.2f}); points differ by "
                      f"{100 * abs(r['points'] - a['points']) / a['points']:.3f} %")
        if args.ply:
            ours, raw = ply_speed(base, PLY_POINTS)
            print(f"PLY      {PLY_POINTS / 1e6:.0f} M points ({15 * PLY_POINTS / 1e9:.2f} GB): {ours:.2f} s, "
                  f"{ours / PLY_TARGET_S:.2f}x of the {PLY_TARGET_S} s target: "
                  f"{'met' if ours <= PLY_TARGET_S else 'MISSED'}; the disk (raw write + fsync of the same "
                  f"bytes) {raw:.2f} s, ours / disk {ours / raw:.2f}")
        if args.scaling:
            print("scaling (normal mode, ours): views x size, seconds, fuse seconds, peak GB, checks, ns per check")
            for views, (w, h) in [(10, (1600, 1152)), (49, (1600, 1152)), (150, (1600, 1152)),
                                  (49, (400, 300)), (49, (800, 576))]:
                sroot = base / f"v{views}_{w}x{h}"
                _ensure_scan(sroot, views, w, h)
                r = _fresh(sroot, "normal", args, args.backend)
                print(f"  {views:4d} x {w}x{h}: {r['seconds']:6.1f} s, fuse {r['fuse_seconds']:6.1f} s, "
                      f"{r['peak_gb']:.2f} GB, {r['checks'] / 1e9:.3f} G checks, "
                      f"{1e9 * r['fuse_seconds'] / r['checks']:.1f} ns per check")
        print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
