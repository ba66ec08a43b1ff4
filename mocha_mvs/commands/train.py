"""``mocha train --config CONFIG [key=value ...] [--resume [CHECKPOINT]]`` (also ``python train_dtu.py ...``).

Multi-GPU: ``torchrun --nproc_per_node N train_dtu.py --config ...`` (one process per GPU; the batch
size is per process).
"""

from __future__ import annotations

import argparse

HELP = "train the stereo or MVS head (one trainer; resumable; DDP under torchrun)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="training YAML (configs/mvs/dtu.yaml, configs/instant/*.yaml)")
    p.add_argument("--resume", nargs="?", const="latest", default=None, metavar="CHECKPOINT",
                   help="continue a run: a checkpoint folder, or nothing for the newest one in out_dir")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config changes, dotted for sections (steps=2000 optim.lr=1e-4 model.iters=8)")


def run(args: argparse.Namespace) -> int:
    import os

    from mocha_mvs.engine.trainer import train

    overrides, resume = list(args.overrides), args.resume
    if resume is not None and "=" in resume and not os.path.isdir(resume):
        # `--resume key=value`: argparse took the first override as the optional checkpoint.
        overrides, resume = [resume, *overrides], "latest"
    result = train(args.config, overrides, resume)
    best = result["best"]
    if best is not None:
        print(f"mocha train: {result['step']} steps in {result['out_dir']}; best {best['metric']} "
              f"{best['value']:.4f} at step {best['step']}")
    return 0
