"""Time and peak memory of one MVS depth map on CPU: the IGEV-MVS-equivalent configuration and the full
MoCha-MVS configuration, 5 views, 32 iterations, 2 threads, at 640x512 and 1600x1152; with
``--official DIR``, the official IGEV-MVS beside the equivalent configuration in the same run.

Each measurement runs in a fresh process (``--one``) so that its peak resident memory (``ru_maxrss``:
weights, activations and the torch runtime together) is its own. Inputs: the DTU scan24 sample (view
23 and its 4 best sources, the 400x300 images resized like MVSTestDataset does), IGEV-MVS recipe weights
(``../shared/reference/random_weights.py``, the fixture's seed) for the equivalent configuration and a
seeded default initialisation for MoCha-MVS. ``--check-chunks`` also runs the equivalent configuration
with the whole depth range warped at once (``depth_chunk=64``) and reports the max abs difference of the
depth maps: the chunked sweep is the same computation (0 expected).

Side by side: ``--official DIR`` (a checkout of gangweiX/IGEV; the code is under
``DIR/IGEV-MVS``) times the official IGEV-MVS with the same recipe weights on the same views (the
inputs ours feeds its forward, written to a file), by ``bench/anchors/igev_mvs_official.py`` with
``PYTHONPATH=DIR/IGEV-MVS`` under ``--python`` (default: this interpreter), interleaved with ours
(ours, official, ours, official, ... ``--repeat`` times). Ours runs under ``--ours-python``, which
defaults to ``--python``, so both sides use one torch build. It prints the medians, the ratio
ours/official of time and peak memory, and the max |depth difference| of the two outputs (the
fixture's suggested tolerance is about 1e-3 mm at 4 iterations and 128x160; it grows with iterations
and size). There is no official MoCha-MVS: ``mocha_mvs`` gets absolute figures only, and so does
everything without ``--official``. The anchor interpreter: see ``bench/stereo_speed.py``.

The work is counted too (``torch.utils.flop_counter`` at 320x256 with 1 and 3 iterations, scaled by the
pixel count, which is exact for these layers at sizes divisible by 32; the official code is counted the
same way), so each time comes with the throughput it implies and its share of this CPU's FP32 FMA peak:
the theoretical one (``bench/sidebyside.py``, from /proc/cpuinfo) and a measured fp32 matmul with the
same threads. Beside them, the throughput of this machine's convolution kernel at the ConvGRU's shape
(one 3x3, 384 -> 128 convolution at 1/4 of 1600x1152, the layer that dominates).

Usage: ``python bench/mvs_speed.py [--sizes 640x512 1600x1152] [--configs igev_mvs mocha_mvs] [--check-chunks]
[--official DIR [--python PY] [--ours-python PY] [--repeat N]]``.
``cpu s`` is the CPU time of the forward (all threads); half of it is a lower bound of the wall time
with 2 threads on an idle machine (perfect scaling), the figure to look at when the machine is
oversubscribed and wall times mostly measure waiting.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import sidebyside as sbs
from anchors._anchor_common import peak_rss_gb, recipe_state

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
ANCHOR = ROOT / "bench" / "anchors" / "igev_mvs_official.py"
COUNT_SIZE = "320x256"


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
        official = recipe_state(SHARED / "reference" / "igev_mvs" / "keys.tsv")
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


def dump_inputs(size: str, path: str) -> None:
    """Write the forward's inputs at ``size`` for the official runner (``igev_mvs_official.py``)."""
    import numpy as np

    names = ("images", "intrinsics", "cam_T_world", "depth_min", "depth_max")
    np.savez(path, **{k: v.numpy() for k, v in zip(names, _inputs(size))})


def run_one(config_name: str, size: str, iters: int, threads: int, overrides: list[str], save: str | None) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    inputs = _inputs(size)
    model = _model(config_name, overrides)
    rss_model = peak_rss_gb()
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
            "time_s": dt, "cpu_s": cpu, "peak_gb": peak_rss_gb(),
            "peak_after_model_gb": rss_model, "finite": bool(np.isfinite(depth).all()),
            "depth_range": [float(depth.min()), float(depth.max())], "python": sys.executable,
            "torch": torch.__version__}


def work_at_count_size(config_name: str, threads: int) -> dict:
    """GFLOP of one forward at 320x256 with 1 and with 3 iterations."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_num_threads(threads)
    inputs, model = _inputs(COUNT_SIZE), _model(config_name, [])
    flops = {}
    for it in (1, 3):
        counter = FlopCounterMode(display=False)
        with torch.inference_mode(), counter:
            model(*inputs, iters=it)
        flops[it] = counter.get_total_flops() / 1e9
    return flops


def scale_gflop(work: dict, size: str, iters: int) -> float:
    """Forward work in GFLOP at ``size`` with ``iters`` iterations from the two counts at 320x256."""
    first, per_iter = work[1], (work[3] - work[1]) / 2
    w, h = (int(v) for v in size.split("x"))
    cw, ch = (int(v) for v in COUNT_SIZE.split("x"))
    return (first + (iters - 1) * per_iter) * (w * h) / (cw * ch)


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


class Sides:
    """How to start ours and the official runner: interpreters, environments, the checkout."""

    def __init__(self, a):
        self.ours_py = a.ours_python or a.python or sys.executable
        self.anchor_py = a.python or sys.executable
        self.code = None if a.official is None else a.official.resolve() / "IGEV-MVS"
        self.threads, self.iters = a.threads, a.iters

    def ours(self, mode: list[str], what: str) -> dict:
        return sbs.run_json([self.ours_py, __file__, *mode], env=sbs.child_env(ROOT), what=what)

    def one(self, config_name: str, size: str, iters: int, overrides: list[str], save: str | None = None) -> dict:
        mode = ["--one", config_name, size, "--iters", str(iters), "--threads", str(self.threads)]
        for o in overrides:
            mode += ["--override", o]
        return self.ours(mode + (["--save", save] if save else []), f"{config_name} {size}")

    def official(self, inputs: str, save: str | None = None, flops: bool = False, iters: int | None = None) -> dict:
        cmd = [self.anchor_py, str(ANCHOR), "--inputs", inputs, "--iters", str(iters or self.iters),
               "--threads", str(self.threads)] + (["--save", save] if save else []) + (["--flops"] if flops else [])
        return sbs.run_json(cmd, env=sbs.child_env(self.code), cwd=self.code, what="official IGEV-MVS")

    def dump(self, size: str, path: str) -> None:
        self.ours(["--dump-inputs", size, path], f"inputs {size}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", nargs="+", default=["640x512", "1600x1152"])
    p.add_argument("--configs", nargs="+", default=["igev_mvs", "mocha_mvs"])
    p.add_argument("--iters", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat", type=int, default=1, help="runs per (size, config), interleaved with the official")
    p.add_argument("--check-chunks", action="store_true")
    p.add_argument("--official", type=Path, default=None,
                   help="checkout of gangweiX/IGEV: time the official IGEV-MVS beside igev_mvs")
    sbs.add_interpreter_args(p, "the official code")
    p.add_argument("--no-fma", action="store_true", help="skip the FMA peak and the matmul ceiling")
    p.add_argument("--no-conv", action="store_true", help="skip the ConvGRU-shaped convolution's throughput")
    p.add_argument("--ceiling-n", type=int, default=3072, help="matrix size of the measured fp32 matmul ceiling")
    p.add_argument("--one", nargs=2, metavar=("CONFIG", "WxH"), help=argparse.SUPPRESS)
    p.add_argument("--override", action="append", default=[], help=argparse.SUPPRESS)
    p.add_argument("--save", default=None, help=argparse.SUPPRESS)
    p.add_argument("--dump-inputs", nargs=2, metavar=("WxH", "NPZ"), help=argparse.SUPPRESS)
    p.add_argument("--count", metavar="CONFIG", help=argparse.SUPPRESS)
    p.add_argument("--conv", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(run_one(a.one[0], a.one[1], a.iters, a.threads, a.override, a.save)))
        return 0
    if a.dump_inputs:
        dump_inputs(*a.dump_inputs)
        print(json.dumps({"written": a.dump_inputs[1]}))
        return 0
    if a.count:
        print(json.dumps(work_at_count_size(a.count, a.threads)))
        return 0
    if a.conv:
        print(json.dumps({"gflops": conv_gflops(a.threads)}))
        return 0
    sides = Sides(a)
    if sides.code is not None and not (sides.code / "core" / "igev_mvs.py").is_file():
        p.error(f"--official {a.official}: no IGEV-MVS/core/igev_mvs.py in it")
    print(f"load average before: {sbs.load1():.2f}; uptime: {os.popen('uptime').read().strip()}", flush=True)
    print(f"ours under {sides.ours_py}" + (f"; official IGEV-MVS ({sides.code}) under {sides.anchor_py}"
                                           if sides.code else ""), flush=True)
    if not a.no_conv:
        conv = sides.ours(["--conv", "--threads", str(a.threads)], "conv kernel")["gflops"]
        print(f"this machine's 3x3 384->128 conv at 288x400, {a.threads} threads: {conv:.1f} GFLOP/s", flush=True)
    peak = ceilings = None
    if not a.no_fma:
        clock = sbs.measure_clock(a.threads)  # the clock measured now, with the threads busy (stereo_speed.py)
        peak = sbs.this_cpu_peak(a.threads, clock)
        print(f"FP32 FMA peak with {a.threads} threads: {peak.describe()}"
              + ("" if clock else "; the clock NOT measured (needs numba): the peak is at the stated clock"))
        pys = [sides.ours_py] + ([sides.anchor_py] if sides.code else [])
        ceilings = {py: sbs.ceiling_for(py, a.threads, a.ceiling_n)["gflops"] for py in dict.fromkeys(pys)}
        for py, g in ceilings.items():
            print(f"measured ceiling: {a.ceiling_n}^2 fp32 matmul, {a.threads} threads, under {py}: {g:.1f} GFLOP/s")
    work = {cfg: sides.ours(["--count", cfg, "--threads", str(a.threads)], f"count {cfg}") for cfg in a.configs}
    if sides.code is not None and "igev_mvs" in a.configs:
        with tempfile.TemporaryDirectory() as d:
            sides.dump(COUNT_SIZE, os.path.join(d, "count.npz"))
            work["official"] = {it: sides.official(os.path.join(d, "count.npz"), flops=True, iters=it)["gflop"]
                                for it in (1, 3)}
    work = {k: {int(it): g for it, g in v.items()} for k, v in work.items()}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in a.sizes:
            inputs = os.path.join(tmp, f"views_{size}.npz")
            for cfg in a.configs:
                anchored = sides.code is not None and cfg == "igev_mvs"
                if anchored:
                    sides.dump(size, inputs)
                saved = {k: os.path.join(tmp, f"{k}_{size}.npy") for k in ("ours", "official")}
                runs = {"ours": [], "official": []}
                for i in range(a.repeat):
                    save = saved["ours"] if anchored and i == 0 else None
                    runs["ours"].append(sides.one(cfg, size, a.iters, [], save))
                    _print_run(cfg, i, runs["ours"][-1])
                    if anchored:
                        runs["official"].append(sides.official(inputs, saved["official"] if i == 0 else None))
                        _print_run("official", i, runs["official"][-1])
                rows.append(_row(cfg, size, a.iters, runs["ours"], scale_gflop(work[cfg], size, a.iters)))
                if anchored:
                    rows.append(_row("official", size, a.iters, runs["official"],
                                     scale_gflop(work["official"], size, a.iters)))
                    _compare(size, saved, rows[-2], rows[-1])
    _table(rows, peak, ceilings, sides)
    if a.check_chunks:
        import numpy as np

        with tempfile.TemporaryDirectory() as d:
            size = a.sizes[0]
            sides.one("igev_mvs", size, a.iters, [], os.path.join(d, "a.npy"))
            sides.one("igev_mvs", size, a.iters, ["depth_chunk=64"], os.path.join(d, "b.npy"))
            diff = float(np.abs(np.load(os.path.join(d, "a.npy")) - np.load(os.path.join(d, "b.npy"))).max())
        print(f"depth_chunk 8 vs 64 at {size}: max |depth difference| = {diff:.3g} mm")
    print(f"load average after: {sbs.load1():.2f}; uptime: {os.popen('uptime').read().strip()}")
    return 0


def _print_run(label: str, i: int, r: dict) -> None:
    print(f"  {label:<10} run {i + 1}: {r['time_s']:.1f} s, {r['cpu_s']:.1f} CPU-s, peak {r['peak_gb']:.2f} GB "
          f"({r['peak_after_model_gb']:.2f} before the forward) "
          f"(finite={r['finite']}, depth {r['depth_range'][0]:.1f}..{r['depth_range'][1]:.1f})", flush=True)


def _row(label: str, size: str, iters: int, runs: list[dict], gflop: float) -> dict:
    return {"label": label, "size": size, "iters": iters, "time_s": statistics.median(r["time_s"] for r in runs),
            "cpu_s": statistics.median(r["cpu_s"] for r in runs), "peak_gb": max(r["peak_gb"] for r in runs),
            "n": len(runs), "gflop": gflop, "python": runs[0].get("python", "?"), "torch": runs[0].get("torch", "?"),
            "times": [r["time_s"] for r in runs]}


def _compare(size: str, saved: dict, ours: dict, official: dict) -> None:
    import numpy as np

    a, b = np.load(saved["ours"]).astype(np.float64), np.load(saved["official"]).astype(np.float64)
    diff = np.abs(a - b)
    print(f"  {size}: ours/official time {ours['time_s'] / official['time_s']:.3f}x (medians "
          f"{ours['time_s']:.1f} / {official['time_s']:.1f} s), "
          f"peak memory {ours['peak_gb'] / official['peak_gb']:.3f}x; "
          f"depth ours vs official (run 1): max |diff| {diff.max():.3g} mm, median {np.median(diff):.3g} mm "
          f"(depth {b.min():.1f}..{b.max():.1f} mm)", flush=True)


def _table(rows: list[dict], peak, ceilings: dict | None, sides: Sides) -> None:
    print(f"{'config':<10} {'size':>10} {'iters':>5} {'runs':>4} {'time s':>8} {'cpu s':>8} {'peak GB':>8} "
          f"{'GFLOP':>7} {'GFLOP/s':>7}" + (f" {'of peak':>7} {'of ceil':>7}" if peak else ""))
    for r in rows:
        rate = r["gflop"] / r["time_s"]
        line = (f"{r['label']:<10} {r['size']:>10} {r['iters']:>5} {r['n']:>4} {r['time_s']:8.1f} {r['cpu_s']:8.1f} "
                f"{r['peak_gb']:8.2f} {r['gflop']:7.0f} {rate:7.1f}")
        if peak:
            py = sides.anchor_py if r["label"] == "official" else sides.ours_py
            line += f" {rate / peak.gflops:7.2f} {rate / ceilings[py]:7.2f}"
        print(line)
    for label in dict.fromkeys(r["label"] for r in rows):
        r = next(r for r in rows if r["label"] == label)
        print(f"  {label}: {r['python']} (torch {r['torch']})")


if __name__ == "__main__":
    sys.exit(main())
