"""Training speed of the instant configs on CPU: samples/s and peak memory, fp32 against bf16 autocast.

    python bench/train_speed.py [--threads 2] [--steps 8] [--size 64x32] [--rounds 1] [--bf16-conv3d]

Each (head, precision) runs in its own process (so the peak RSS is its own), on random tensors of the
instant configs' shapes (stereo: crop 32x64 at the default size, batch 2; MVS: 3 views, batch 2), through the
trainer's own task code (``mocha_mvs.engine.tasks``): autocast forward + loss, backward, clipping, AdamW.
Prints samples/s, the peak RSS and the peak RSS above the process's state before the first step, and the
bf16/fp32 ratios. ``bf16`` is the trainer's CPU ``mixed``: bf16 autocast with the 3-D convolutions in
float32 (``mocha_core.layers.Conv3d``). ``--bf16-conv3d`` adds, as the anchor of that choice, bf16
autocast with plain ``nn.Conv3d`` forwards (oneDNN's bf16 3-D kernels, what ``mixed`` ran before issue 25);
it is refused on CPUs with AVX512_BF16, whose bf16 Conv3d backward gives non-finite gradients and has
corrupted the heap (``../shared/repro/bf16_conv3d_grad.py``). ``--rounds N`` repeats every variant N times,
interleaved, and reports the median of the per-process medians.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = {"stereo": "configs/instant/stereo.yaml", "mvs": "configs/instant/mvs.yaml"}


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def one(head: str, precision: str, threads: int, steps: int, size: tuple[int, int]) -> dict:
    import torch

    from mocha_mvs.config import load_config
    from mocha_mvs.engine.config import TrainConfig, resolve_model_config_path
    from mocha_mvs.engine.tasks import make_task
    from mocha_mvs.engine.trainer import freeze_batchnorm, resolve_freeze_bn

    torch.set_num_threads(threads)
    path = os.path.join(REPO, CONFIGS[head])
    cfg = load_config(TrainConfig, path, [f"precision={'fp32' if precision == 'fp32' else 'mixed'}"])
    task = make_task(cfg, resolve_model_config_path(cfg.model_config, path))
    torch.manual_seed(0)
    model = task.build_model()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    w, h = size
    b = cfg.batch_size
    g = torch.Generator().manual_seed(0)
    if head == "stereo":
        ch, cw = cfg.data.augment.crop
        batch = {"left": torch.rand(b, 3, ch, cw, generator=g) * 255,
                 "right": torch.rand(b, 3, ch, cw, generator=g) * 255,
                 "disp": torch.rand(b, 1, ch, cw, generator=g) * 16,
                 "valid": torch.ones(b, 1, ch, cw, dtype=torch.bool)}
    else:
        v = cfg.data.num_views
        K = torch.tensor([[120.0, 0, w / 2], [0, 120.0, h / 2], [0, 0, 1]]).expand(b, v, 3, 3).clone()
        T = torch.eye(4).expand(b, v, 4, 4).clone()
        T[:, :, 0, 3] = torch.arange(v).float() * 20.0
        batch = {"images": torch.rand(b, v, 3, h, w, generator=g), "intrinsics": K, "cam_T_world": T,
                 "depth_min": torch.full((b,), 500.0), "depth_max": torch.full((b,), 900.0),
                 "depth": 500 + 400 * torch.rand(b, 1, h, w, generator=g),
                 "mask": torch.ones(b, 1, h, w, dtype=torch.bool)}
    if precision == "bf16_conv3d":
        import mocha_core.layers as layers

        layers.Conv3d.forward = torch.nn.Conv3d.forward
        layers.ConvTranspose3d.forward = torch.nn.ConvTranspose3d.forward
    autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision != "fp32" else None

    def step():
        model.train()
        freeze_batchnorm(model, resolve_freeze_bn(cfg))
        if autocast is None:
            loss, _, _ = task.loss(model, batch, torch.device("cpu"))
        else:
            with autocast():
                loss, _, _ = task.loss(model, batch, torch.device("cpu"))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    base = _rss_mb()
    step()  # warm-up (allocator, oneDNN primitive caches)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    times.sort()
    median = times[len(times) // 2]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"head": head, "precision": {"mixed": "bf16"}.get(precision, precision), "batch": b,
            "samples_per_s": b / median, "median_step_s": median, "peak_rss_mb": peak,
            "peak_above_start_mb": peak - base}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--size", default="64x32", help="MVS image size WxH (multiples of 32)")
    ap.add_argument("--rounds", type=int, default=1, help="runs of every variant, interleaved (median reported)")
    ap.add_argument("--bf16-conv3d", action="store_true",
                    help="also time bf16 autocast with oneDNN's bf16 3-D convolutions (refused on AVX512_BF16 CPUs)")
    ap.add_argument("--one", nargs=2, metavar=("HEAD", "PRECISION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    if args.one:
        print(json.dumps(one(args.one[0], args.one[1], args.threads, args.steps, size)))
        return
    from device_check import cpu_isa  # bench/ is on sys.path: the script's own folder

    if args.bf16_conv3d and cpu_isa()["flags"].get("avx512_bf16", False):
        print("train_speed: --bf16-conv3d refused: this CPU has AVX512_BF16, where oneDNN's bf16 Conv3d backward "
              "is broken (../shared/repro/bf16_conv3d_grad.py)", file=sys.stderr)
        sys.exit(2)
    variants = ["fp32", "mixed"] + (["bf16_conv3d"] if args.bf16_conv3d else [])
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"threads {args.threads}, {args.steps} timed steps (median), {args.rounds} round(s) interleaved, "
          f"load average {' '.join(load)}")
    runs: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.rounds):
        for head in ("stereo", "mvs"):
            for precision in variants:
                out = subprocess.run([sys.executable, __file__, "--one", head, precision, "--threads",
                                      str(args.threads), "--steps", str(args.steps), "--size", args.size],
                                     capture_output=True, text=True, check=True, cwd=REPO)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                runs.setdefault((head, r["precision"]), []).append(r)
    res = {}
    for (head, precision), rs in runs.items():
        rs = sorted(rs, key=lambda r: r["median_step_s"])
        r = res[head, precision] = rs[len(rs) // 2]
        spread = f", runs {rs[0]['median_step_s']:.3f}-{rs[-1]['median_step_s']:.3f} s" if len(rs) > 1 else ""
        print(f"{head:6s} {precision:11s}: {r['samples_per_s']:.2f} samples/s (batch {r['batch']}, step "
              f"{r['median_step_s']:.3f} s{spread}), peak RSS {r['peak_rss_mb']:.0f} MB "
              f"({r['peak_above_start_mb']:.0f} MB above start)")
    for head in ("stereo", "mvs"):
        f32, b16 = res[head, "fp32"], res[head, "bf16"]
        print(f"{head:6s} bf16/fp32: speed x{b16['samples_per_s'] / f32['samples_per_s']:.2f}, "
              f"peak memory above start x{b16['peak_above_start_mb'] / max(f32['peak_above_start_mb'], 1e-9):.2f}")
        if (head, "bf16_conv3d") in res:
            old = res[head, "bf16_conv3d"]
            print(f"{head:6s} bf16 (float32 3-D convs) / bf16 (bf16 3-D convs): speed "
                  f"x{b16['samples_per_s'] / old['samples_per_s']:.2f}")
    with open("/proc/loadavg") as f:
        print(f"load average at the end {' '.join(f.read().split()[:3])}")


if __name__ == "__main__":
    main()
