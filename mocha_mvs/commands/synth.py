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


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.data.synthetic.generate import generate_scan

    for k in range(args.scans):
        s = generate_scan(args.out, k + 1, size=args.size, num_views=args.views, seed=args.seed,
                          stereo=args.stereo, profile=args.profile, write_rig=(k == 0), workers=args.workers)
        print(f"scan{s.scan}: {s.num_views} views {s.size[0]}x{s.size[1]}, objects {', '.join(s.objects[1:])}; "
              f"GT depth {s.gt_depth_range[0]:.1f}..{s.gt_depth_range[1]:.1f} mm, cams "
              f"{s.test_depth_range[0]:g} {s.test_depth_range[1]:g}; {s.stl_points} STL points; "
              f"{'stereo; ' if s.stereo else ''}{s.seconds:.1f} s")
    print(f"wrote {args.out}: Cameras/, Rectified/, Depths/, Depths_raw/, scan*/, Points/stl/, ObsMask/"
          f"{', stereo/' if args.stereo else ''}")
    return 0
