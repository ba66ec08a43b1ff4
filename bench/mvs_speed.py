"""Time and peak memory of one MVS depth map on CPU: the IGEV-MVS-equivalent configuration and the full
MoCha-MVS configuration, 5 views, 32 iterations, 2 threads, at 640x512 and 1600x1152.

Baseline (issue 7): the official IGEV-MVS took 188 s and 4.8 GB for one 1600x1152 depth map on a
2-core machine; the target for the equivalent configuration is <= 0.6x both, with identical output.

Each measurement runs in a fresh process (``--one``) so that its peak resident memory (``ru_maxrss``:
weights, activations and the torch runtime together) is its own. Inputs: the DTU scan24 sample (view
23 and its 4 best sources, the 400x300 images resized like MVSTestDataset does), IGEV-MVS recipe weights
(``../shared/reference/random_weights.py``, the fixture's seed) for the equivalent configuration and a
seeded default initialisation for MoCha-MVS. ``--check-chunks`` also runs the equivalent configuration
with the whole depth range warped at once (``depth_chunk=64``) and reports the max abs difference of the
depth maps: the chunked sweep is the same computation (0 expected).

The work is counted too (``torch.utils.flop_counter`` at 320x256 with 1 and 3 iterations, scaled by the
pixel count, which is exact for these layers at sizes divisible by 32), so each time comes with the
throughput it implies, beside the throughput of this machine's convolution kernel at the ConvGRU's
shape (one 3x3, 384 -> 128 convolution at 1/4 of 1600x1152, the layer that dominates): a time target
that would need more GFLOP/s than the kernel reaches cannot be met with the same arithmetic.

Usage: ``python bench/mvs_speed.py [--sizes 640x512 1600x1152] [--configs igev_mvs mocha_mvs] [--check-chunks]``.
Note the machine load (``uptime``) with the figures: timings on a shared machine are upper bounds.
``cpu s`` is the CPU time of the forward (all threads); half of it is a lower bound of the wall time
with 2 threads on an idle machine (perfect scaling), the figure to look at when the machine is
oversubscribed and wall times mostly measure waiting.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
OFFICIAL = {"time_s": 188.0, "peak_gb": 4.8}  # IGEV-MVS, 1600x1152, 5 views, 32 iterations, 2 cores


def _scan_dir() -> str:
    d = tempfile.mkdtemp(prefix="mvs_bench_")
    q = SHARED / "data" / "dtu_scan24" / "quarter"
    shutil.copytree(q / "images", os.path.join(d, "images"))
    shutil.copytree(q / "cams", os.path.join(d, "cams"))
    shutil.copy(SHARED / "data" / "dtu_scan24" / "pair.txt", os.path.join(d, "pair.txt"))
    return d


def _model(config_name: str, overrides: list[str]):
    import torch

    from mocha_mvs.checkpoints import load_state_strict
    from mocha_mvs.config import load_config
    from mocha_mvs.convert_igev_mvs import convert_igev_mvs
    from mocha_mvs.mvs import MochaMVS, MVSConfig

    cfg = load_config(MVSConfig, ROOT / "configs" / "mvs" / f"{config_name}.yaml", overrides)
    torch.manual_seed(0)
    model = MochaMVS(cfg)
    if config_name == "igev_mvs":
        spec = importlib.util.spec_from_file_location("random_weights", SHARED / "reference" / "random_weights.py")
        rw = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(rw)
        official = rw.make_state_dict(rw.read_keys(SHARED / "reference" / "igev_mvs" / "keys.tsv"))
        _, state = convert_igev_mvs(official, "recipe", timm_stem_act=cfg.timm_stem_act)
        load_state_strict(model, state, "recipe")
    return model.eval()


def _inputs(size: str) -> tuple:
    """The forward's positional inputs at ``size`` (WxH): view 23 and its 4 best sources."""
    from mocha_mvs.data.dtu import MVSTestDataset

    w, h = (int(s) for s in size.split("x"))
    scan = _scan_dir()
    try:
        item = MVSTestDataset([scan], num_views=5, image_size=(w, h), pixel_center=False, ref_views=[23])[0]
    finally:
        shutil.rmtree(scan, ignore_errors=True)
    return (item["images"][None], item["intrinsics"][None], item["cam_T_world"][None],
            item["depth_min"][None].double(), item["depth_max"][None].double())


def run_one(config_name: str, size: str, iters: int, threads: int, overrides: list[str], save: str | None) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    inputs = _inputs(size)
    model = _model(config_name, overrides)
    rss_model = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    t0 = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    with torch.inference_mode():
        out = model(*inputs, iters=iters)
    dt = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    depth = out.depth[0, 0].numpy()
    if save:
        np.save(save, depth)
    return {"config": config_name, "size": size, "iters": iters, "threads": threads, "overrides": overrides,
            "time_s": dt, "cpu_s": cpu, "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2,
            "peak_after_model_gb": rss_model, "finite": bool(np.isfinite(depth).all()),
            "depth_range": [float(depth.min()), float(depth.max())]}


@functools.cache
def _work_320x256(config_name: str) -> tuple[float, float]:
    """(GFLOP with 1 iteration, GFLOP per further iteration) of one forward at 320x256."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    inputs, model = _inputs("320x256"), _model(config_name, [])
    flops = {}
    for it in (1, 3):
        counter = FlopCounterMode(display=False)
        with torch.inference_mode(), counter:
            model(*inputs, iters=it)
        flops[it] = counter.get_total_flops() / 1e9
    return flops[1], (flops[3] - flops[1]) / 2


def count_gflop(config_name: str, size: str, iters: int) -> float:
    """Forward work in GFLOP (convolutions, matmuls) at ``size`` with ``iters`` iterations."""
    first, per_iter = _work_320x256(config_name)
    w, h = (int(v) for v in size.split("x"))
    return (first + (iters - 1) * per_iter) * (w * h) / (320 * 256)


def conv_gflops(threads: int, repeats: int = 3) -> float:
    """Throughput of this machine's 3x3, 384 -> 128 convolution at 288x400 (median of ``repeats``)."""
    import torch

    torch.set_num_threads(threads)
    x, wt, b = torch.randn(1, 384, 288, 400), torch.randn(128, 384, 3, 3), torch.randn(128)
    times = []
    with torch.inference_mode():
        torch.nn.functional.conv2d(x, wt, b, padding=1)
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.nn.functional.conv2d(x, wt, b, padding=1)
            times.append(time.perf_counter() - t0)
    return 2 * 384 * 128 * 9 * 288 * 400 / sorted(times)[len(times) // 2] / 1e9


def _spawn(config_name: str, size: str, iters: int, threads: int, overrides: list[str], save: str | None = None):
    cmd = [sys.executable, __file__, "--one", config_name, size, "--iters", str(iters), "--threads", str(threads)]
    for o in overrides:
        cmd += ["--override", o]
    if save:
        cmd += ["--save", save]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{config_name} {size} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", nargs="+", default=["640x512", "1600x1152"])
    p.add_argument("--configs", nargs="+", default=["igev_mvs", "mocha_mvs"])
    p.add_argument("--iters", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--check-chunks", action="store_true")
    p.add_argument("--one", nargs=2, metavar=("CONFIG", "WxH"), help=argparse.SUPPRESS)
    p.add_argument("--override", action="append", default=[], help=argparse.SUPPRESS)
    p.add_argument("--save", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(run_one(a.one[0], a.one[1], a.iters, a.threads, a.override, a.save)))
        return 0
    print(f"uptime: {os.popen('uptime').read().strip()}")
    peak = conv_gflops(a.threads)
    official_gflop = count_gflop("igev_mvs", "1600x1152", 32)
    print(f"this machine's 3x3 384->128 conv at 288x400, {a.threads} threads: {peak:.1f} GFLOP/s; the official "
          f"{OFFICIAL['time_s']:.0f} s for {official_gflop:.0f} GFLOP (IGEV-MVS, 1600x1152, 32 iterations) implies "
          f"{official_gflop / OFFICIAL['time_s']:.1f} GFLOP/s, the 0.6x target "
          f"{official_gflop / (0.6 * OFFICIAL['time_s']):.1f} GFLOP/s")
    print(f"{'config':<10} {'size':>10} {'iters':>5} {'time s':>8} {'cpu s':>8} {'peak GB':>8} {'x time':>7} "
          f"{'x mem':>6} {'GFLOP':>7} {'GFLOP/s':>7}")
    for size in a.sizes:
        for cfg in a.configs:
            gflop = count_gflop(cfg, size, a.iters)
            r = _spawn(cfg, size, a.iters, a.threads, [])
            # The baseline is one 1600x1152 depth map with 32 iterations; other settings get no ratio
            # (memory is given a ratio at any iteration count: the peak is in the sweep/hourglass).
            rt = r["time_s"] / OFFICIAL["time_s"] if size == "1600x1152" and a.iters == 32 else float("nan")
            rm = r["peak_gb"] / OFFICIAL["peak_gb"] if size == "1600x1152" else float("nan")
            print(f"{cfg:<10} {size:>10} {a.iters:>5} {r['time_s']:8.1f} {r.get('cpu_s', float('nan')):8.1f} "
                  f"{r['peak_gb']:8.2f} {rt:7.2f} {rm:6.2f} {gflop:7.0f} {gflop / r['time_s']:7.1f}"
                  f"   (finite={r['finite']}, depth {r['depth_range'][0]:.1f}..{r['depth_range'][1]:.1f})", flush=True)
    if a.check_chunks:
        import numpy as np

        with tempfile.TemporaryDirectory() as d:
            size = a.sizes[0]
            _spawn("igev_mvs", size, a.iters, a.threads, [], os.path.join(d, "a.npy"))
            _spawn("igev_mvs", size, a.iters, a.threads, ["depth_chunk=64"], os.path.join(d, "b.npy"))
            diff = float(np.abs(np.load(os.path.join(d, "a.npy")) - np.load(os.path.join(d, "b.npy"))).max())
        print(f"depth_chunk 8 vs 64 at {size}: max |depth difference| = {diff:.3g} mm")
    print(f"baseline: official IGEV-MVS {OFFICIAL['time_s']:.0f} s, {OFFICIAL['peak_gb']} GB at 1600x1152; "
          f"target <= 0.6x both")
    print(f"uptime: {os.popen('uptime').read().strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
