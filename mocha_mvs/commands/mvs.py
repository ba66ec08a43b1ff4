"""``mocha mvs --weights W --scan-dir SCAN --out OUT [--views 5] [--iters N] [--ref-views ...]``.

Writes depth maps, confidence, colour-mapped previews and cameras per reference view (all views of
``pair.txt`` by default) with :func:`mocha_mvs.inference.run_mvs`, whose docstring lists the files.

``--scan-dir`` is a test scan folder (``images/``, ``cams/`` or ``cams_1/``, ``pair.txt``) or a DTU
*training* root with ``--train-scan N`` (``Rectified/scanN_train/`` images at ``--light``, default 3,
cameras from ``Cameras_1/scanN_train/``, ``Cameras_1/train/``, ``Cameras/train/`` or ``Cameras/``; the
quarter-resolution training K are scaled by 4: see ``mocha_mvs.io.train_scan``).

Every file is written atomically; a view whose outputs all exist is skipped, so an interrupted run
resumes where it stopped. Image sizes must be multiples of 32: use the files' size (the default), or
``--image-size WxH`` (DTU test set: ``1600x1152``, as IGEV-MVS), or ``--max-size N`` (longest side at
most N, each side rounded down to a multiple of 32). Resizing changes the aspect ratio as IGEV-MVS
does (no crop) and scales K by the model's convention.

``--device`` (default ``auto``: the GPU if torch sees one) and ``--precision`` (default ``fp32``) are
:mod:`mocha_mvs.device`'s; on CUDA the run sets ``cudnn.benchmark`` (one image size for every view).
"""

from __future__ import annotations

import argparse

from mocha_mvs.device import add_device_arguments

HELP = "multi-view depth maps (and confidence) for the reference views of an MVSNet-format scan"
# Shared with mocha stereo and mocha reconstruct. No number: the default differs per checkpoint (the
# bundled mvs-tiny-synth's is 8, a converted IGEV-MVS's 32), so the summary line prints the value used.
ITERS_HELP = "update iterations (default: the checkpoint's config.iters, which the summary line prints)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", required=True, help="mocha MVS checkpoint (.safetensors; see mocha convert)")
    p.add_argument("--scan-dir", required=True,
                   help="scan folder with images/, cams/ (or cams_1/) and pair.txt, or a DTU training root "
                        "(Rectified/, Cameras/) with --train-scan")
    add_training_root_arguments(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--views", type=int, default=5, help="reference + source views per depth map (5)")
    p.add_argument("--iters", type=int, default=None, help=ITERS_HELP)
    p.add_argument("--ref-views", type=int, nargs="+", default=None, help="only these reference views")
    p.add_argument("--image-size", default=None, help="resize every image to WxH first (e.g. 1600x1152)")
    p.add_argument("--max-size", type=int, default=None,
                   help="resize so the longest side is at most this, each side a multiple of 32")
    # --num-depths is the option's old name, kept so that old command lines run.
    p.add_argument("--cam-planes", "--num-depths", dest="cam_num_planes", type=int, default=None, metavar="N",
                   help="planes a 'DEPTH_MIN DEPTH_INTERVAL' cam line stands for when turned into a range "
                        "(min + interval * scale * (N - 1); default MVSNet's 192); not the network's planes")
    p.add_argument("--interval-scale", type=float, default=1.06,
                   help="interval scale for such a line (1.06, the MVSNet/IGEV-MVS DTU test setting)")
    add_device_arguments(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_training_root_arguments(p: argparse.ArgumentParser) -> None:
    """The options that pick the scan and cameras (shared by ``mocha mvs`` and ``mocha fuse``)."""
    p.add_argument("--cam-dir", default=None,
                   help="camera folder inside the scan (default: cams/ if present, else cams_1/; IGEV-MVS reads "
                        "cams_1/ on DTU); in a training root relative to the root, may contain {scan}")
    p.add_argument("--train-scan", type=int, default=None, metavar="N",
                   help="--scan-dir is a DTU training root: run its scan N (Rectified/scanN_train)")
    p.add_argument("--light", type=int, default=3, help="training root: light index 0..6 (3, all lights on)")
    p.add_argument("--intrinsics-scale", type=float, default=None,
                   help="training root: factor from the cam files' K to the images' K (default: 4 for the "
                        "quarter-resolution Cameras*/train cams, 1 for Cameras/)")


def run(args: argparse.Namespace) -> int:
    import torch

    from mocha_mvs.inference import run_mvs

    if args.threads:
        torch.set_num_threads(args.threads)
    res = run_mvs(args.weights, args.scan_dir, args.out, views=args.views, iters=args.iters, ref_views=args.ref_views,
                  image_size=args.image_size, max_size=args.max_size, cam_num_planes=args.cam_num_planes,
                  interval_scale=args.interval_scale, cam_dir=args.cam_dir, train_scan=args.train_scan,
                  light=args.light, intrinsics_scale=args.intrinsics_scale, progress=not args.no_progress,
                  device=args.device, precision=args.precision)
    print(res.summary())
    return 0
