"""``mocha sfm IMAGES_DIR OUT``: structure from motion through pycolmap, then ``mocha colmap-import``.

See :mod:`mocha_mvs.custom.sfm` for the stages and files; needs ``pip install -e '.[sfm]'``.
"""

from __future__ import annotations

import argparse

from mocha_mvs.commands.colmap_import import add_import_arguments

HELP = "structure from motion on CPU (pycolmap) from a folder of photos to a COLMAP model and an MVSNet-format scan"

# Written here and in mocha_mvs.custom.sfm; --help stays fast without importing the library.
_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE",
                  "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")


def add_sfm_arguments(p: argparse.ArgumentParser,
                      max_size_help: str = "longest image side for features and the scan (default: the photos' "
                                           "size)") -> None:
    """The SfM options (shared with ``mocha reconstruct``, whose --max-size has another default)."""
    p.add_argument("--matcher", default="exhaustive", choices=["exhaustive", "sequential"],
                   help="exhaustive: every pair (unordered photos, default); sequential: each image with its next "
                        "--overlap (video, ordered shots)")
    p.add_argument("--overlap", type=int, default=10, help="sequential matcher: neighbours per image (10)")
    p.add_argument("--max-size", type=int, default=None, help=max_size_help)
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=_CAMERA_MODELS,
                   help="COLMAP camera model to estimate (default SIMPLE_RADIAL; PINHOLE for undistorted images)")
    p.add_argument("--single-camera", action="store_true",
                   help="all photos share one camera (same body, lens and zoom)")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads (default: all; SfM's features, matching and mapping take one unless "
                        "--fast-nondeterministic)")
    p.add_argument("--fast-nondeterministic", action="store_true",
                   help="SfM's features, matching and mapping on every thread: faster, but the model (and all "
                        "that follows) changes run to run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images_dir", help="folder of photos (.jpg, .png, .tif, .bmp)")
    p.add_argument("out", help="output folder: database.db, sparse/, undistorted/, scan/")
    add_sfm_arguments(p)
    add_import_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="COLMAP's random seed (0)")
    p.add_argument("--verbose", action="store_true", help="show COLMAP's own log")


def run(args: argparse.Namespace) -> int:
    from mocha_mvs.custom.sfm import run_sfm

    res = run_sfm(args.images_dir, args.out, matcher=args.matcher, max_size=args.max_size,
                  camera_model=args.camera_model, single_camera=args.single_camera, overlap=args.overlap,
                  threads=args.threads, seed=args.seed, deterministic=not args.fast_nondeterministic,
                  num_src=args.num_src,
                  depth_percentiles=args.depth_percentiles, margin=args.margin, verbose=args.verbose)
    print(res.summary())
    return 0
