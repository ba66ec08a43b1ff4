"""``mocha stereo --weights W LEFT RIGHT --out DISP.pfm [--png DISP.png] [--iters N] [--device auto]
[--precision fp32]``."""

from __future__ import annotations

import argparse

from mocha_mvs.commands.mvs import ITERS_HELP
from mocha_mvs.device import add_device_arguments

HELP = "estimate a left-referenced disparity map from a rectified stereo pair with a MoCha-Stereo checkpoint"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", required=True, help="mocha checkpoint (.safetensors; see mocha convert)")
    p.add_argument("left", help="left image")
    p.add_argument("right", help="right image (same size)")
    p.add_argument("--out", required=True, help="output disparity, PFM (float32, pixels)")
    p.add_argument("--png", default=None, help="also write a colour-mapped PNG")
    p.add_argument("--iters", type=int, default=None, help=ITERS_HELP)
    add_device_arguments(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def run(args: argparse.Namespace) -> int:
    import torch

    from mocha_mvs.inference import run_stereo
    from mocha_mvs.io.images import write_image
    from mocha_mvs.io.pfm import write_pfm
    from mocha_mvs.viz import disparity_to_colour

    if args.threads:
        torch.set_num_threads(args.threads)
    res = run_stereo(args.weights, args.left, args.right, iters=args.iters, device=args.device,
                     precision=args.precision)
    disp = res.disparity
    write_pfm(args.out, disp)
    if args.png:
        write_image(args.png, disparity_to_colour(disp))
    print(f"{args.out}: {disp.shape[1]}x{disp.shape[0]} disparity, {res.iters_text()} on {res.device} "
          f"({res.precision}), {res.seconds:.2f} s, "
          f"range {disp.min():.2f} .. {disp.max():.2f} px")
    return 0
