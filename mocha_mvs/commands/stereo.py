"""``mocha stereo --weights W LEFT RIGHT --out DISP.pfm [--png DISP.png] [--iters 16]``."""

from __future__ import annotations

import argparse

HELP = "estimate a left-referenced disparity map from a rectified stereo pair with a MoCha-Stereo checkpoint"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", required=True, help="mocha checkpoint (.safetensors; see mocha convert)")
    p.add_argument("left", help="left image")
    p.add_argument("right", help="right image (same size)")
    p.add_argument("--out", required=True, help="output disparity, PFM (float32, pixels)")
    p.add_argument("--png", default=None, help="also write a colour-mapped PNG")
    p.add_argument("--iters", type=int, default=None, help="update iterations (default: the checkpoint's, 16)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def disparity_to_colour(disp, vmin: float | None = None, vmax: float | None = None):
    """``H x W`` float disparity -> ``H x W x 3`` uint8 RGB (turbo colour map; non-finite pixels black)."""
    import cv2
    import numpy as np

    d = np.asarray(disp, dtype=np.float64)
    finite = np.isfinite(d)
    if not finite.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.min(d[finite])) if vmin is None else vmin
    hi = float(np.max(d[finite])) if vmax is None else vmax
    scaled = np.zeros_like(d) if hi <= lo else (np.where(finite, d, lo) - lo) / (hi - lo)
    u8 = np.clip(np.round(scaled * 255.0), 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~finite] = 0
    return rgb


def run(args: argparse.Namespace) -> int:
    import time

    import torch

    from mocha_mvs.api import load_model
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.io.images import read_image, write_image
    from mocha_mvs.io.pfm import write_pfm

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.iters is not None and args.iters < 1:
        raise MochaInputError(f"--iters must be >= 1, got {args.iters}")
    left = read_image(args.left)
    right = read_image(args.right)
    if left.shape != right.shape:
        raise MochaInputError(f"{args.left} is {left.shape[1]}x{left.shape[0]} but {args.right} is "
                              f"{right.shape[1]}x{right.shape[0]}; a rectified pair has one size")
    model = load_model(args.weights, expect_head="mocha_stereo")
    to_t = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None].float()  # noqa: E731 - H x W x 3 -> 1 x 3 x H x W
    t0 = time.perf_counter()
    with torch.inference_mode():
        disp = model(to_t(left), to_t(right), iters=args.iters)[0, 0].numpy()
    dt = time.perf_counter() - t0
    write_pfm(args.out, disp)
    if args.png:
        write_image(args.png, disparity_to_colour(disp))
    iters = args.iters or model.config.iters
    print(f"{args.out}: {disp.shape[1]}x{disp.shape[0]} disparity, {iters} iterations, {dt:.2f} s, "
          f"range {disp.min():.2f} .. {disp.max():.2f} px")
    return 0
