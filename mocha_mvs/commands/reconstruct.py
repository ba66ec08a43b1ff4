"""``mocha reconstruct IMAGES_DIR OUT``: photos to a fused point cloud (sfm, import, mvs, fuse; --mesh).

See :mod:`mocha_mvs.custom.reconstruct`; every stage is skipped when its output exists.
"""

from __future__ import annotations

import argparse

from mocha_mvs.commands.mvs import ITERS_HELP
from mocha_mvs.commands.sfm import add_sfm_arguments
from mocha_mvs.device import add_device_arguments

HELP = "photos to a fused point cloud in one command: sfm, colmap-import, mvs, fuse (and --mesh), resumable"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images_dir", help="folder of photos (.jpg, .png, .tif, .bmp)")
    p.add_argument("out", help="output folder: sparse/, undistorted/, scan/, mvs/, fused.ply (mesh.ply)")
    p.add_argument("--weights", default="mvs-tiny-synth",
                   help="MVS checkpoint or bundled model name (default: the bundled mvs-tiny-synth)")
    # None: the library's default (mocha_mvs.custom.reconstruct.DEFAULT_MAX_SIZE), which the help quotes.
    add_sfm_arguments(p, max_size_help="longest image side for features, the scan and the depth maps (default "
                                       "1600; photos are never enlarged)")
    p.add_argument("--views", type=int, default=5, help="reference + source views per depth map (5)")
    p.add_argument("--iters", type=int, default=None, help=ITERS_HELP)
    p.add_argument("--conf-thresh", type=float, default=None,
                   help="fusion confidence threshold (default: 0 for mvs-tiny-synth, whose confidence is not "
                        "calibrated, else 0.3)")
    p.add_argument("--mesh", action="store_true", help="also write OUT/mesh.ply, a Poisson surface trimmed by density")
    p.add_argument("--mesh-depth", type=int, default=None, help="Poisson octree depth (default 9)")
    p.add_argument("--mesh-trim", type=float, default=None,
                   help="remove mesh vertices below this density quantile (default 0.1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_device_arguments(p)


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.custom.reconstruct import reconstruct

    res = reconstruct(args.images_dir, args.out, weights=args.weights, max_size=args.max_size, mesh=args.mesh,
                      matcher=args.matcher, overlap=args.overlap, camera_model=args.camera_model,
                      single_camera=args.single_camera, views=args.views, iters=args.iters,
                      conf_thresh=args.conf_thresh, mesh_depth=args.mesh_depth, mesh_trim=args.mesh_trim,
                      threads=args.threads, deterministic=not args.fast_nondeterministic,
                      progress=not args.no_progress,
                      device=args.device, precision=args.precision)
    print(res.summary())
    return 0
