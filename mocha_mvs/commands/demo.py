"""``mocha demo [--out DIR]`` and ``mocha demo --stereo``: the whole product on one machine, offline.

Without ``--stereo``: a held-out synthetic DTU-format scan -> ``mocha mvs`` (bundled ``mvs-tiny-synth``)
-> ``mocha fuse`` -> DTU evaluation against the synthetic ground truth; prints acc / comp / overall and
the time of each stage; writes depth and confidence PNGs, the fused PLY, error-coloured PLYs and
``summary.png``. With ``--stereo``: the bundled ``stereo-tiny-synth`` and OpenCV StereoSGBM on the
Middlebury 2014 Motorcycle pair bundled with scikit-image (``pip install -e '.[demo]'``); prints EPE
and bad-2 of both and writes disparity PNGs. See :mod:`mocha_mvs.demo`.
"""

from __future__ import annotations

import argparse

from mocha_mvs.device import add_device_arguments

HELP = "run the main job end to end on a held-out synthetic scan (or, with --stereo, on a real stereo pair)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--stereo", action="store_true",
                   help="the stereo demo: skimage's Motorcycle pair, bundled stereo model beside StereoSGBM")
    p.add_argument("--weights", default=None,
                   help="bundled model name or checkpoint (default: mvs-tiny-synth, or stereo-tiny-synth)")
    p.add_argument("--size", default=None, help="MVS demo: rendered image size WxH, multiples of 32 (default 640x512)")
    p.add_argument("--views", type=int, default=10, help="MVS demo: cameras to render, each a reference view (10)")
    p.add_argument("--src-views", type=int, default=5, help="MVS demo: views per depth map (5)")
    p.add_argument("--seed", type=int, default=None, help="MVS demo: scene seed (default: the held-out 9001)")
    p.add_argument("--conf-thresh", type=float, default=0.0,
                   help="MVS demo: fusion keeps pixels with confidence above this (default 0: the tiny model's "
                        "confidence is not calibrated, median ~0.18, so fusion relies on geometric consistency; "
                        "mocha fuse's own default is 0.3)")
    p.add_argument("--iters", type=int, default=None, help="update iterations (default: the checkpoint's)")
    add_device_arguments(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def run(args: argparse.Namespace) -> int:
    import time

    from mocha_mvs.demo import DEMO_SEED, DEMO_SIZE, run_mvs_demo, run_stereo_demo
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.heads import DIVISOR

    t0 = time.perf_counter()
    if args.stereo:
        res = run_stereo_demo(args.out, weights=args.weights or "stereo-tiny-synth", iters=args.iters,
                              threads=args.threads, device=args.device, precision=args.precision)
        print(f"wrote {res.files['mocha_png']}, disp_sgbm.png, disp_gt.png, summary.png "
              f"({time.perf_counter() - t0:.1f} s in all)")
        return 0
    try:
        w, h = DEMO_SIZE if args.size is None else (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise MochaInputError(f"--size {args.size!r}: expected WxH, e.g. 640x512") from None
    if w % DIVISOR or h % DIVISOR or w < 2 * DIVISOR or h < 2 * DIVISOR:
        raise MochaInputError(f"--size {w}x{h}: both sides must be multiples of {DIVISOR}, at least {2 * DIVISOR}")
    if not 2 <= args.views <= 49:
        raise MochaInputError(f"--views {args.views}: the DTU-like rig has 2..49 cameras")
    if not 2 <= args.src_views <= args.views:
        raise MochaInputError(f"--src-views {args.src_views}: expected 2..--views ({args.views})")
    res = run_mvs_demo(args.out, weights=args.weights or "mvs-tiny-synth", size=(w, h), views=args.views,
                       src_views=args.src_views, seed=DEMO_SEED if args.seed is None else args.seed,
                       iters=args.iters, threads=args.threads, conf_thresh=args.conf_thresh, device=args.device,
                       precision=args.precision)
    s = res.seconds
    print(f"DTU evaluation (mm): acc {res.acc:.3f}  comp {res.comp:.3f}  overall {res.overall:.3f}")
    print(f"time (s): synth {s['synth']:.1f}  mvs {s['mvs']:.1f}  fuse {s['fuse']:.1f}  eval {s['eval']:.1f}  "
          f"figure {s['figure']:.1f}  total {s['total']:.1f}")
    print(f"wrote {args.out}/: mvs/depth_png/, mvs/confidence_png/, {res.files['fused']}, {res.files['error_ply']}, "
          f"{res.files['summary']}")
    return 0
