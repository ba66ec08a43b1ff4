"""A stereo checkpoint beside OpenCV StereoSGBM on the real pairs, in one run and on the same pixels.

The pairs: the four Middlebury v2 pairs in ``../shared/data/middlebury_v2_4pairs`` (quarter size) and
the Middlebury 2014 Motorcycle pair that scikit-image ships. Both methods are scored on every GT
pixel; SGBM's holes are filled as ``mocha demo --stereo`` fills them (``fill_holes``), and SGBM's
disparity range is the pair's GT maximum + 8 px, as in the demo and ``tests/test_real_data.py``.

These are evaluation pairs: use this to report a finished model, never to choose a checkpoint or a
setting (the bundled model is the checkpoint with the best validation on synthetic scans).

    python tools/stereo_real_eval.py [--weights stereo-tiny-synth] [--iters N] [--threads 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

MIDDLEBURY = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "middlebury_v2_4pairs"


def real_pairs(middlebury: Path = MIDDLEBURY):
    """Yield ``(name, left, right, gt, valid)``: H x W x 3 uint8 images, H x W float64 GT disparity, bool mask."""
    import skimage.data

    from mocha_mvs.data.stereo_datasets import StereoDataset

    ds = StereoDataset("middlebury_v2", middlebury)
    for i in range(len(ds)):
        item = ds[i]
        left = item["left"].permute(1, 2, 0).numpy().astype(np.uint8)
        right = item["right"].permute(1, 2, 0).numpy().astype(np.uint8)
        yield (Path(ds.samples[i][0]).parent.name, left, right, item["disp"][0].numpy().astype(np.float64),
               item["valid"][0].numpy().astype(bool))
    left, right, gt = skimage.data.stereo_motorcycle()
    gt = gt.astype(np.float64)
    yield "motorcycle", left, right, gt, np.isfinite(gt) & (gt > 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="stereo-tiny-synth", help="a checkpoint path or a bundled name")
    ap.add_argument("--iters", type=int, default=None, help="update iterations (default: the checkpoint's)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--middlebury", type=Path, default=MIDDLEBURY)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()

    import torch

    from mocha_mvs.api import load_model
    from mocha_mvs.demo import fill_holes, sgbm_disparity
    from mocha_mvs.evaluation.metrics import stereo_metrics
    from mocha_mvs.inference import run_stereo
    from mocha_mvs.io.atomic import atomic_open

    torch.set_num_threads(args.threads)
    model = load_model(args.weights, expect_head="mocha_stereo")
    rows = []
    print(f"{args.weights}: load average {os.getloadavg()[0]:.2f}")
    print("| pair | size | max GT disp | model bad-2 / EPE | StereoSGBM bad-2 / EPE | model s |")
    print("|---|---|---|---|---|---|")
    for name, left, right, gt, valid in real_pairs(args.middlebury):
        t0 = time.perf_counter()
        pred = run_stereo(model, left, right, iters=args.iters).disparity
        seconds = time.perf_counter() - t0
        sgbm = fill_holes(sgbm_disparity(left, right, max_disp=int(np.ceil(gt[valid].max())) + 8))
        m, s = stereo_metrics(pred, gt, valid), stereo_metrics(sgbm, gt, valid)
        h, w = gt.shape
        rows.append({"pair": name, "size": [w, h], "model": m, "sgbm": s, "seconds": seconds})
        print(f"| {name} | {w}x{h} | {gt[valid].max():.0f} | {m['bad_2.0']:.1f} % / {m['epe']:.2f} px "
              f"| {s['bad_2.0']:.1f} % / {s['epe']:.2f} px | {seconds:.1f} |")
    below = [r["pair"] for r in rows if r["model"]["bad_2.0"] < r["sgbm"]["bad_2.0"]]
    print(f"bad-2 below StereoSGBM on {len(below)} of {len(rows)} pairs: {', '.join(below) or 'none'}")
    if args.json:
        with atomic_open(args.json, "w") as f:
            json.dump({"weights": args.weights, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
