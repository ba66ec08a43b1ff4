"""MoCha-Stereo forward time and peak memory, beside the official code when its checkout is given.

Official V1.1 configuration (``configs/stereo/official_v1_1.yaml``), batch 1, fp32, test mode, REMP
included, 320x640 input, 16 iterations, 2 CPU threads. Weights: the fixtures' recipe
(``../shared/reference/random_weights.py``, seed 0) under the official names, converted with
``convert_official`` for ours, so both codes compute the same function. Input: Middlebury *cones*
(``../shared/data/middlebury_v2_4pairs``) resized to the size (seeded noise if the pair is missing).

Each repeat runs in a fresh process, which reports its own peak RSS (weights included). Besides wall
time each run reports its own CPU seconds and the CPU seconds that *other* processes used meanwhile
(from /proc/stat), so a contended run can be recognised and left out of the median; the summary says
how many runs each side dropped, the range of the runs kept, and calls the times a tie when the two
sides' ranges overlap.

    python bench/stereo_speed.py [--size 320x640] [--iters 16] [--threads 2] [--repeat 3] [--flops]
    python bench/stereo_speed.py --official DIR [--python PY] [--ours-python PY] [--repeat 5]

With ``--official DIR`` (a checkout of ZYangChen/MoCha-Stereo; its code is under
``DIR/MoCha-Stereo``) the official forward is timed in the same run, interleaved with ours (ours, official,
ours, official, ...), by ``bench/anchors/mocha_stereo_official.py`` with ``PYTHONPATH=DIR/MoCha-Stereo``
under ``--python`` (default: this interpreter). Ours runs under ``--ours-python``, which defaults to
``--python``, so both sides use one torch build. The script prints the medians, the ratio ours/official,
and the max |difference| of the two outputs (the fixture's tolerance for ``final`` is 2e-4 at 4
iterations; differences grow with iterations). Without the checkout it prints absolute figures only.

It also prints, for each forward, the share of this CPU's FP32 FMA peak it reaches (the FLOP count
below over the median time, against the theoretical peak at the clock measured in the run (a
dependent integer chain on the same threads, ``sidebyside.measure_clock``; the nominal clock of
/proc/cpuinfo where numba is missing) and against a measured fp32 matmul with the same threads;
``--no-fma`` skips this).

The anchor interpreter (timm needs torchvision, which does not import beside the project's CPU torch):

    nice -n 19 python -m venv /work/anchor-venv
    nice -n 19 /work/anchor-venv/bin/pip install torch==2.14.1 torchvision==0.29.1 timm opt_einsum \
        scikit-learn scipy tqdm numpy open3d
    # ours under the same torch (imported through PYTHONPATH, no install of the project needed):
    nice -n 19 /work/anchor-venv/bin/pip install pyyaml safetensors opencv-python-headless plyfile \
        trimesh scikit-image

``--flops`` counts the forward's floating-point work on the meta device (no timing, immune to load)
and the work the official code does on top of it that has no effect on the output (the 1/4 MCA
branch, the dense all-ones "high-pass" convolutions, mask features on iterations that are not
upsampled), which bounds what output-preserving savings can give.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

import sidebyside as sbs
from anchors._anchor_common import cpu_jiffies, peak_rss_gb, recipe_state

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
ANCHOR = ROOT / "bench" / "anchors" / "mocha_stereo_official.py"
FINAL_TOL = 2e-4  # ../shared/reference/mocha_stereo/README.md, 'final' at 4 iterations


def _config():
    from mocha_mvs.config import load_config
    from mocha_mvs.stereo import StereoConfig

    return load_config(StereoConfig, ROOT / "configs" / "stereo" / "official_v1_1.yaml")


def _model():
    """Ours, the official configuration, with the recipe weights the anchor loads."""
    import torch

    from mocha_mvs.convert import convert_official
    from mocha_mvs.stereo import MochaStereo

    cfg = _config()
    official = recipe_state(SHARED / "reference" / "mocha_stereo" / "keys_v1_1.tsv")
    converted, state = convert_official(official, "recipe v1_1", iters=cfg.iters)
    if dataclasses.replace(converted, notes=cfg.notes) != cfg:
        raise SystemExit(f"configs/stereo/official_v1_1.yaml differs from the converted official config:\n"
                         f"{cfg}\n{converted}")
    with torch.device("meta"):  # skip the random init that the load overwrites
        model = MochaStereo(cfg).eval()
    model.load_state_dict(state, strict=True, assign=True)
    return model


def make_inputs(h: int, w: int, path: str) -> str:
    """Write ``left``/``right`` (1 x 3 x H x W float32, 0..255) for both sides; returns what they are."""
    import numpy as np

    pair = SHARED / "data" / "middlebury_v2_4pairs" / "cones"
    try:
        import cv2

        views = [cv2.imread(str(pair / n), cv2.IMREAD_COLOR) for n in ("im2.png", "im6.png")]
        if any(v is None for v in views):
            raise FileNotFoundError(pair)
        views = [cv2.resize(v[:, :, ::-1], (w, h), interpolation=cv2.INTER_AREA) for v in views]
        what = f"Middlebury cones resized to {h}x{w}"
    except (ImportError, FileNotFoundError):
        rng = np.random.default_rng(0)
        views = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(2)]
        what = f"seeded uniform noise {h}x{w} (cones pair not found)"
    left, right = (np.ascontiguousarray(v.transpose(2, 0, 1)[None]).astype(np.float32) for v in views)
    np.savez(path, left=left, right=right)
    return what


def _run(args) -> None:
    import time

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    model = _model()
    rss_model = peak_rss_gb()
    data = np.load(args.inputs)
    left, right = torch.from_numpy(data["left"]), torch.from_numpy(data["right"])
    with torch.inference_mode():
        model(left, right, iters=1)  # warm-up (oneDNN primitive creation, allocator)
        busy0, hz = cpu_jiffies()
        own0 = time.process_time()
        t0 = time.perf_counter()
        out = model(left, right, iters=args.iters).estimate
        wall = time.perf_counter() - t0
        own = time.process_time() - own0
        busy1, _ = cpu_jiffies()
    if args.save:
        np.save(args.save, out.numpy())
    print(json.dumps({"wall_s": wall, "own_cpu_s": own, "other_cpu_s": max(0.0, (busy1 - busy0) / hz - own),
                      "peak_rss_gb": peak_rss_gb(),
                      "peak_after_model_gb": rss_model,
                      "out_mean": float(out.mean()), "python": sys.executable, "torch": torch.__version__}))


def _count(h: int, w: int, iters: int) -> dict:
    """Our forward's work and the official code's extra work without effect, in GFLOP (meta device)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from mocha_mvs.stereo import MochaStereo

    with torch.device("meta"):
        model = MochaStereo(_config()).eval()
        left = torch.zeros(1, 3, h, w)
    counter = FlopCounterMode(display=False, depth=1)
    with torch.inference_mode(), counter:
        model(left, left, iters=iters)
    parts = {k.split(".", 1)[1]: sum(v.values()) / 1e9 for k, v in counter.get_flop_counts().items()
             if k.count(".") == 1}
    h4, w4 = h // 4, w // 4
    c4, c8, c16 = 256, 192, 448  # MCA inputs per scale (V1.1 concatenates the views: 2C)
    dense_hp = sum(2 * (2 * c) ** 2 * 9 * (h4 * w4 // 4 ** i) for i, c in enumerate((c4, c8, c16)))
    quarter_mca = 2 * (2 * c4 * 4 * 9 + 4 * 27 * c4) * h4 * w4
    masks = (iters - 1) * 2 * 128 * 32 * 9 * h4 * w4
    return {"total": counter.get_total_flops() / 1e9, "parts": parts, "dense_hp": dense_hp / 1e9,
            "quarter_mca": quarter_mca / 1e9, "masks": masks / 1e9,
            "extra": (dense_hp + quarter_mca + masks) / 1e9}


def _flops(args) -> None:
    c = _count(args.h, args.w, args.iters)
    total, extra = c["total"], c["extra"]
    print(f"forward {args.h}x{args.w}, {args.iters} iters: {total:.1f} GFLOP; " +
          ", ".join(f"{k} {v:.1f}" for k, v in sorted(c["parts"].items(), key=lambda kv: -kv[1])[:6]))
    print(f"official extra work without effect: {extra:.1f} GFLOP (dense high-pass {c['dense_hp']:.1f}, "
          f"1/4 MCA {c['quarter_mca']:.1f}, unused mask features {c['masks']:.1f}) -> ours is "
          f"{total / (total + extra):.3f}x the official work")


def _ours_cmd(py: str, args, mode: list[str]) -> list[str]:
    return [py, __file__, *mode, "--size", args.size, "--iters", str(args.iters), "--threads", str(args.threads)]


def _line(label: str, i: int, r: dict) -> str:
    return (f"  run {i + 1} {label:<8}: {r['wall_s']:.2f} s wall, {r['own_cpu_s']:.1f} own CPU-s, "
            f"{r['other_cpu_s']:.1f} other processes' CPU-s, peak RSS {r['peak_rss_gb']:.2f} GB "
            f"({r['peak_after_model_gb']:.2f} GB before the forward)")


def _median(runs: list[dict]) -> tuple[float, list[dict], str]:
    """Median wall time over the quiet runs, those runs, and a note saying how many were dropped as
    contended (other processes used >= 10 % of the run's own CPU time meanwhile). With no quiet run
    every run counts, and the note says the figure is not valid."""
    quiet = [r for r in runs if r["other_cpu_s"] < 0.1 * r["own_cpu_s"]]
    if not quiet:
        return statistics.median(r["wall_s"] for r in runs), runs, "ALL RUNS CONTENDED: not a valid figure"
    note = f"{len(quiet)} quiet runs, {len(runs) - len(quiet)} dropped as contended"
    return statistics.median(r["wall_s"] for r in quiet), quiet, note


def verdict(ours: list[float], anchor: list[float]) -> str:
    """'faster' or 'slower' only when the two sides' ranges of run times do not overlap, else 'a tie'."""
    if max(ours) < min(anchor):
        return "ours faster (the ranges do not overlap)"
    if min(ours) > max(anchor):
        return "ours slower (the ranges do not overlap)"
    return "a tie (the ranges overlap)"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="320x640", help="HxW")
    p.add_argument("--iters", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--flops", action="store_true", help="count the work instead of timing it")
    p.add_argument("--official", type=Path, default=None,
                   help="checkout of the official MoCha-Stereo repository: time it beside ours")
    sbs.add_interpreter_args(p, "the official code")
    p.add_argument("--no-fma", action="store_true", help="skip the FLOP count, peak and matmul ceiling")
    p.add_argument("--ceiling-n", type=int, default=3072, help="matrix size of the measured fp32 matmul ceiling")
    p.add_argument("--_run", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--_count", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--inputs", default=None, help=argparse.SUPPRESS)
    p.add_argument("--save", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.h, args.w = (int(v) for v in args.size.lower().split("x"))
    if args._run:
        _run(args)
        return 0
    if args._count:
        print(json.dumps(_count(args.h, args.w, args.iters)))
        return 0
    if args.flops:
        _flops(args)
        return 0
    ours_py = args.ours_python or args.python or sys.executable
    anchor_py = args.python or sys.executable
    code = None
    if args.official is not None:
        code = args.official.resolve() / "MoCha-Stereo"
        if not (code / "core" / "mocha_stereo.py").is_file():
            p.error(f"--official {args.official}: no MoCha-Stereo/core/mocha_stereo.py in it")
    print(f"MoCha-Stereo official V1.1, {args.h}x{args.w}, {args.iters} iters, {args.threads} threads, fp32; "
          f"load average before: {sbs.load1():.2f}", flush=True)
    ours_env = sbs.child_env(ROOT)  # our package from this tree, under whichever interpreter
    runs: dict[str, list[dict]] = {"ours": [], "official": []}
    with tempfile.TemporaryDirectory(prefix="stereo_bench_") as tmp:
        inputs = os.path.join(tmp, "pair.npz")
        print(f"input: {make_inputs(args.h, args.w, inputs)}; weights: the fixtures' recipe (seed 0)", flush=True)
        saved = {k: os.path.join(tmp, f"{k}.npy") for k in runs}
        for i in range(args.repeat):
            cmd = _ours_cmd(ours_py, args, ["--_run", "--inputs", inputs])
            r = sbs.run_json(cmd + (["--save", saved["ours"]] if i == 0 else []), env=ours_env, what="ours")
            runs["ours"].append(r)
            print(_line("ours", i, r), flush=True)
            if code is None:
                continue
            cmd = [anchor_py, str(ANCHOR), "--inputs", inputs, "--iters", str(args.iters),
                   "--threads", str(args.threads)] + (["--save", saved["official"]] if i == 0 else [])
            r = sbs.run_json(cmd, env=sbs.child_env(code), cwd=code, what="official MoCha-Stereo")
            runs["official"].append(r)
            print(_line("official", i, r), flush=True)
        if code is not None:
            import numpy as np

            a, b = np.load(saved["ours"]), np.load(saved["official"])
            diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
            verdict = "within" if diff.max() <= FINAL_TOL else "ABOVE"
            print(f"output ours vs official (run 1): max |diff| {diff.max():.3g} px, median {np.median(diff):.3g} "
                  f"(values {b.min():.2f}..{b.max():.2f}); {verdict} the fixture's {FINAL_TOL:g} for 'final' "
                  f"at 4 iterations", flush=True)
        medians, kept_walls = {}, {}
        for side, rs in runs.items():
            if not rs:
                continue
            med, kept, how = _median(rs)
            medians[side], kept_walls[side] = med, [r["wall_s"] for r in kept]
            print(f"{side}: {sbs.side_label(rs[0])}; median wall {med:.2f} s ({how}; kept: "
                  f"{sbs.spread(kept_walls[side])}; all: {sbs.spread([r['wall_s'] for r in rs])}); "
                  f"peak RSS {max(r['peak_rss_gb'] for r in rs):.2f} GB", flush=True)
        if "official" in medians:
            peaks = {side: max(r["peak_rss_gb"] for r in rs) for side, rs in runs.items()}
            print(f"ratio ours/official: time {medians['ours'] / medians['official']:.3f}x, "
                  f"peak RSS {peaks['ours'] / peaks['official']:.3f}x; time: "
                  f"{verdict(kept_walls['ours'], kept_walls['official'])}")
        if not args.no_fma:
            _fma(args, ours_py, anchor_py, code, medians, inputs)
    print(f"load average after: {sbs.load1():.2f}")
    return 0


def _fma(args, ours_py: str, anchor_py: str, code: Path | None, medians: dict, inputs: str) -> None:
    ours = sbs.run_json(_ours_cmd(ours_py, args, ["--_count"]), env=sbs.child_env(ROOT), what="FLOP count")
    # The clock measured now, with the threads busy as in the timed forwards: a boosting CPU's peak is
    # above the nominal clock's (no numba: the stated clock, and the line says so).
    clock = sbs.measure_clock(args.threads)
    peak = sbs.this_cpu_peak(args.threads, clock)
    print(f"FP32 FMA peak of this CPU with {args.threads} threads: {peak.describe()}"
          + ("" if clock else "; the clock NOT measured (needs numba): the peak is at the stated clock"))
    ceilings = {py: sbs.ceiling_for(py, args.threads, args.ceiling_n)["gflops"]
                for py in dict.fromkeys([ours_py] + ([anchor_py] if code else []))}
    for py, g in ceilings.items():
        print(f"measured ceiling: {args.ceiling_n}^2 fp32 matmul, {args.threads} threads, under {py}: {g:.1f} GFLOP/s")
    print(sbs.fma_share_lines("ours", ours["total"], medians["ours"], peak, ceilings[ours_py]))
    if code is not None:
        anchor = sbs.run_json([anchor_py, str(ANCHOR), "--flops", "--size", args.size, "--iters", str(args.iters),
                               "--threads", str(args.threads), "--inputs", inputs],
                              env=sbs.child_env(code), cwd=code, what="official FLOP count")
        print(f"official work counted (on {anchor.get('counted_on', '?')}): {anchor['gflop']:.1f} GFLOP "
              f"(ours {ours['total']:.1f} + the estimated "
              f"extra without effect {ours['extra']:.1f} = {ours['total'] + ours['extra']:.1f})")
        print(sbs.fma_share_lines("official", anchor["gflop"], medians["official"], peak, ceilings[anchor_py]))


if __name__ == "__main__":
    sys.exit(main())
