"""``mocha fuse``: fuse the depth maps of one or more scans into binary PLY point clouds.

``--device`` is :mod:`mocha_mvs.device`'s (default ``auto``); the device sets the chunk size, the maps
kept on it and the uploads (:func:`mocha_mvs.fusion.fuse.device_settings`). ``--precision`` is accepted
so that one command line serves ``mocha mvs`` and ``mocha fuse``, but selects nothing: the checks are
geometry (sub-pixel reprojection, relative depth errors of 1e-3) and run in float32, or float64 with
``--float64``, whatever it says; anything but fp32 is noted once.
"""

from __future__ import annotations

import argparse
import os
import re

from mocha_mvs.commands.mvs import add_training_root_arguments
from mocha_mvs.device import add_device_arguments
from mocha_mvs.evaluation.naming import DEFAULT_METHOD

HELP = "fuse depth maps (depth_est/, confidence/) of MVSNet-format scans into point clouds (PLY)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scan-dir", required=True,
                   help="scan folder (images/, cams/, pair.txt); with --scans, the folder holding scanN/ folders; "
                   "or a DTU training root (Rectified/, Cameras/) with --train-scan")
    p.add_argument("--depth-dir", required=True,
                   help="folder with depth_est/{view:08d}.pfm and optional confidence/; with --scans, the folder "
                   "holding scanN/ depth folders")
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", help="output PLY file (one scan)")
    out.add_argument("--out-dir", help="output folder; files are named {method}{scan:03d}_l3.ply (official DTU naming)")
    p.add_argument("--scans", type=int, nargs="+", default=None, help="scan numbers to fuse (needs --out-dir)")
    p.add_argument("--scan-id", type=int, default=None,
                   help="scan number for the official name of a single scan (default: from a scanN folder name)")
    p.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"method name in official file names (default: {DEFAULT_METHOD}, as mocha eval-dtu's)")
    p.add_argument("--mode", default="dynamic", choices=["normal", "dynamic", "igev"],
                   help="normal: 1 px / 0.01 / >= 3 views; dynamic (default): levels 2..10 at i/4 px, i/1300; "
                   "igev: IGEV-MVS's per-scan bisection of the dynamic thresholds (for comparability only)")
    add_device_arguments(p, precision_help="accepted for one command line with mocha mvs, but selects nothing "
                         "here: fusion's checks are geometry and run in float32 (float64 with --float64) whatever "
                         "it says")
    p.add_argument("--pair", default=None, help="pair file (default: SCAN/pair.txt)")
    add_training_root_arguments(p)
    p.add_argument("--num-src", type=int, default=None, help="use at most this many ranked sources (default: all)")
    p.add_argument("--conf-thresh", type=float, default=0.3,
                   help="keep pixels with confidence > this (default 0.3, IterMVS/IGEV-MVS's photo_thres; "
                   "not used in igev mode)")
    p.add_argument("--no-confidence", action="store_true", help="ignore confidence/ maps")
    p.add_argument("--pixel-thresh", type=float, default=1.0, help="normal mode: reprojection error, px (1)")
    p.add_argument("--rel-thresh", type=float, default=0.01, help="normal mode: relative depth error (0.01)")
    p.add_argument("--min-views", type=int, default=3, help="normal mode: consistent sources needed (3)")
    p.add_argument("--dynamic-t", type=float, default=0.0, help="dynamic mode: t of i/(4*10^t), i/(1300*10^t) (0)")
    p.add_argument("--rescale-cams", default="no", choices=["no", "pixel-center", "mvsnet"],
                   help="depth maps of another size than the images: scale K (pixel-centre rule or MVSNet's "
                   "K[:2] *= s) and resize the images; default: refuse")
    p.add_argument("--voxel", type=float, default=None, help="Open3D voxel downsampling, voxel edge in mm")
    p.add_argument("--sor", type=int, default=None, metavar="K",
                   help="Open3D statistical outlier removal with K neighbours")
    p.add_argument("--sor-std", type=float, default=2.0, help="std ratio of --sor (default 2.0)")
    p.add_argument("--normals", action="store_true", help="estimate normals with Open3D and write them")
    p.add_argument("--overwrite", action="store_true", help="re-fuse scans whose output exists")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--float64", action="store_true",
                   help="run the consistency checks in float64 (slower: 1.6x on the numba kernels)")
    p.add_argument("--backend", default="auto", choices=["auto", "numba", "torch"],
                   help="auto (default): the numba kernels on the CPU where numba is installed (the fast extra), "
                   "else the torch path; the torch path is the one on CUDA")
    p.add_argument("--quiet", action="store_true", help="print only warnings and the summary")


def _jobs(args) -> list[tuple[str, str, str, str]]:
    """(label, scan folder, depth folder, output path) per scan."""
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.evaluation.naming import official_name

    if args.train_scan is not None:
        if args.scans:
            raise MochaInputError("--train-scan fuses one scan of a training root: drop --scans")
        n = args.train_scan
        return [(f"scan{n}", args.scan_dir, args.depth_dir,
                 args.out or os.path.join(args.out_dir, official_name(args.method, n)))]
    if args.scans:
        if not args.out_dir:
            raise MochaInputError("--scans writes one file per scan: give --out-dir, not --out")
        return [(f"scan{n}", os.path.join(args.scan_dir, f"scan{n}"), os.path.join(args.depth_dir, f"scan{n}"),
                 os.path.join(args.out_dir, official_name(args.method, n))) for n in args.scans]
    if args.out:
        return [(os.path.basename(os.path.normpath(args.scan_dir)), args.scan_dir, args.depth_dir, args.out)]
    scan_id = args.scan_id
    if scan_id is None:
        m = re.fullmatch(r"scan(\d+)", os.path.basename(os.path.normpath(args.scan_dir)))
        if not m:
            raise MochaInputError(f"{args.scan_dir}: cannot tell the scan number from the folder name; "
                                  "pass --scan-id N (or --out FILE)")
        scan_id = int(m.group(1))
    return [(f"scan{scan_id}", args.scan_dir, args.depth_dir,
             os.path.join(args.out_dir, official_name(args.method, scan_id)))]


def run(args: argparse.Namespace) -> int:
    import torch

    from mocha_mvs.device import resolve_device
    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import console_log, fuse_to_ply, resolve_backend

    device = resolve_device(args.device)  # refused before any scan is looked at
    resolve_backend(args.backend, device)
    if args.threads:
        torch.set_num_threads(args.threads)
    log = console_log(quiet=args.quiet)
    if args.precision != "fp32":
        log(f"--precision {args.precision}: fusion's checks are geometry and run in "
            f"{'float64' if args.float64 else 'float32'} whatever the network's precision was")
    config = FusionConfig(mode=args.mode, pixel_thresh=args.pixel_thresh, rel_thresh=args.rel_thresh,
                          min_views=args.min_views, dynamic_t=args.dynamic_t,
                          conf_thresh=None if args.no_confidence else args.conf_thresh, num_src=args.num_src)

    for label, scan_dir, depth_dir, out in _jobs(args):
        if os.path.exists(out) and not args.overwrite:
            print(f"{label}: {out} exists, skipped (pass --overwrite to fuse again)")
            continue
        fused = fuse_to_ply(scan_dir, depth_dir, out, config=config, cam_dir=args.cam_dir, pair_path=args.pair,
                            rescale=args.rescale_cams, train_scan=args.train_scan, light=args.light,
                            intrinsics_scale=args.intrinsics_scale, device=device,
                            dtype=torch.float64 if args.float64 else torch.float32, backend=args.backend,
                            voxel=args.voxel,
                            outlier_neighbors=args.sor, outlier_std=args.sor_std, normals=args.normals,
                            label=label, log=log)
        print(fused.summary())
    return 0
