"""``mocha synth OUT``: render synthetic scans in the DTU training, test, evaluation and stereo layouts."""

from __future__ import annotations

import argparse

HELP = "render synthetic DTU-format scans with exact GT (training, test, evaluation and stereo layouts)"


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 400x300, got {text!r}") from None
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output root (training, test and evaluation layouts side by side)")
    p.add_argument("--scans", type=int, default=1, help="number of scans, written as scan1..scanN (default 1)")
    p.add_argument("--size", type=_size, default=(400, 300), help="image size WxH, multiples of 4 (default 400x300)")
    p.add_argument("--views", type=int, default=49, help="cameras of the DTU-like rig, 2..49 (default 49)")
    p.add_argument("--seed", type=int, default=0, help="seed of rig, scenes and noise (default 0)")
    p.add_argument("--stereo", action="store_true", help="also write rectified stereo pairs with GT disparity")
    p.add_argument("--profile", default="default", choices=["default", "hard"],
                   help="scene profile: hard adds thin structures, more low-texture and shiny surfaces")
    p.add_argument("--workers", type=int, default=2, help="rendering threads (output does not depend on it)")
    p.add_argument("--lights", type=int, nargs="+", default=list(range(7)), metavar="L",
                   help="light indices 0..6 to write under Rectified/ (default: all 7); the test and stereo "
                        "layouts use light 3 either way, and every written image has the bytes of a full run")
    p.add_argument("--train-only", action="store_true",
                   help="write only the training layout (Cameras/, Rectified/, Depths/, Depths_raw/) and, with "
                        "--stereo, stereo/: no scanN/, Points/, ObsMask/ and no STL sampling (much faster)")
    p.add_argument("--baseline-range", type=float, nargs=2, default=[50.0, 50.0], metavar=("LO", "HI"),
                   help="stereo baseline in mm, drawn per view log-uniformly in [LO, HI] from its own seeded "
                        "stream (default 50 50: every pair 50 mm, as before); calib.txt records it")


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.data.synthetic.generate import generate_scan

    for k in range(args.scans):
        s = generate_scan(args.out, k + 1, size=args.size, num_views=args.views, seed=args.seed,
                          stereo=args.stereo, profile=args.profile, write_rig=(k == 0), workers=args.workers,
                          lights=args.lights, train_only=args.train_only, baseline_range=args.baseline_range)
        test = ("training only; " if s.train_only else
                f"cams {s.test_depth_range[0]:g} {s.test_depth_range[1]:g}; {s.stl_points} STL points; ")
        stereo = ""
        if s.stereo:
            lo, hi = min(s.baselines), max(s.baselines)
            stereo = f"stereo {lo:.1f} mm; " if lo == hi else f"stereo {lo:.1f}..{hi:.1f} mm; "
        print(f"scan{s.scan}: {s.num_views} views {s.size[0]}x{s.size[1]}, objects {', '.join(s.objects[1:])}; "
              f"GT depth {s.gt_depth_range[0]:.1f}..{s.gt_depth_range[1]:.1f} mm, {test}{stereo}{s.seconds:.1f} s")
    written = ["Cameras/", "Rectified/", "Depths/", "Depths_raw/"]
    if not args.train_only:
        written += ["scan*/", "Points/stl/", "ObsMask/"]
    if args.stereo:
        written.append("stereo/")
    print(f"wrote {args.out}: {', '.join(written)}")
    return 0
