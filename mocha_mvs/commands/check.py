"""``mocha check SCAN``: validate an MVSNet-format scan folder and print what was read."""

from __future__ import annotations

import argparse

HELP = "validate a DTU/MVSNet-format scan (images, cams, pair.txt) and print its cameras"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan", help="scan folder with images/, cams/ (or cams_1/) and pair.txt")
    p.add_argument("--cam-dir", default=None, help="camera folder name (default: cams, else cams_1)")
    p.add_argument("--pair", default=None, help="pair file (default: SCAN/pair.txt)")
    p.add_argument("--depth-line", default=None, choices=["min_interval", "min_max", "min_interval_num_max"],
                   help="require this depth-line variant in every camera file")


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.io.images import image_size
    from mocha_mvs.io.scan import find_scan
    from mocha_mvs.rig import unconverging_views

    scan = find_scan(args.scan, cam_dir=args.cam_dir, pair_path=args.pair)
    views = scan.view_ids
    sizes = {image_size(scan.images[v]) for v in views}
    variants = set()
    depth_ranges = []
    for v in views:
        cam = scan.camera(v, expect_depth_line=args.depth_line)
        variants.add(cam.depth_line.value)
        if cam.depth_line.value != "none":
            depth_ranges.append(cam.depth_range())
    print(f"scan        {scan.root}")
    print(f"views       {len(views)} with image and camera ({scan.cam_dir}/), {len(scan.pairs)} reference views "
          "in pair.txt")
    print(f"image size  {', '.join(f'{w}x{h}' for w, h in sorted(sizes))}")
    cam0 = scan.camera(views[0])
    print(f"K (view {views[0]})  fx={cam0.K[0, 0]:.3f} fy={cam0.K[1, 1]:.3f} cx={cam0.K[0, 2]:.3f} "
          f"cy={cam0.K[1, 2]:.3f}")
    print(f"depth line  {', '.join(sorted(variants))}")
    if depth_ranges:
        lo = min(r[0] for r in depth_ranges)
        hi = max(r[1] for r in depth_ranges)
        print(f"depth range {lo:.3f} .. {hi:.3f} (over all views)")
    bad = unconverging_views(scan)
    if bad:
        raise MochaInputError(
            f"{scan.root}: the optical axes of views {bad[:10]} and their best source view do not meet in front of "
            "both cameras within the depth range: check the extrinsics' convention (world-to-camera) and unit")
    print("rig         the optical axes of every reference view and its best source meet in front of both cameras, "
          "within the depth range")
    return 0
