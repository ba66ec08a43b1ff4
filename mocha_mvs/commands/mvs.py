"""``mocha mvs --weights W --scan-dir SCAN --out OUT [--views 5] [--iters 32] [--ref-views ...]``.

Writes, per reference view ``v`` (all views of ``pair.txt`` by default):

* ``OUT/depth_est/{v:08d}.pfm``: depth in the cameras' units (mm on DTU), 0 = invalid;
* ``OUT/confidence/{v:08d}.pfm``: the head's confidence in [0, 1] (see ``mocha_mvs.mvs``);
* ``OUT/depth_png/{v:08d}.png`` and ``OUT/confidence_png/{v:08d}.png``: colour-mapped previews
  (depth over the view's depth range, confidence over [0, 1]);
* ``OUT/cams/{v:08d}_cam.txt``: the camera at the resolution of the depth map (fusion needs it when the
  images were resized), with the depth range used.

``--scan-dir`` is a test scan folder (``images/``, ``cams/`` or ``cams_1/``, ``pair.txt``) or a DTU
*training* root with ``--train-scan N`` (``Rectified/scanN_train/`` images at ``--light``, default 3,
cameras from ``Cameras_1/scanN_train/``, ``Cameras_1/train/``, ``Cameras/train/`` or ``Cameras/``; the
quarter-resolution training K are scaled by 4: see ``mocha_mvs.io.train_scan``).

Every file is written atomically; a view whose outputs all exist is skipped, so an interrupted run
resumes where it stopped. Image sizes must be multiples of 32: use the files' size (the default), or
``--image-size WxH`` (DTU test set: ``1600x1152``, as IGEV-MVS), or ``--max-size N`` (longest side at
most N, each side rounded down to a multiple of 32). Resizing changes the aspect ratio as IGEV-MVS
does (no crop) and scales K by the model's convention.
"""

from __future__ import annotations

import argparse
import os

HELP = "multi-view depth maps (and confidence) for the reference views of an MVSNet-format scan"

DIVISOR = 32


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", required=True, help="mocha MVS checkpoint (.safetensors; see mocha convert)")
    p.add_argument("--scan-dir", required=True,
                   help="scan folder with images/, cams/ (or cams_1/) and pair.txt, or a DTU training root "
                        "(Rectified/, Cameras/) with --train-scan")
    add_training_root_arguments(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--views", type=int, default=5, help="reference + source views per depth map (5)")
    p.add_argument("--iters", type=int, default=None, help="update iterations (default: the checkpoint's, 32)")
    p.add_argument("--ref-views", type=int, nargs="+", default=None, help="only these reference views")
    p.add_argument("--image-size", default=None, help="resize every image to WxH first (e.g. 1600x1152)")
    p.add_argument("--max-size", type=int, default=None,
                   help="resize so the longest side is at most this, each side a multiple of 32")
    p.add_argument("--num-depths", type=int, default=192,
                   help="planes of a 'DEPTH_MIN DEPTH_INTERVAL' cam line when turned into a range (192)")
    p.add_argument("--interval-scale", type=float, default=1.06,
                   help="interval scale for such a line (1.06, the MVSNet/IGEV-MVS DTU test setting)")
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


def output_paths(out: str, view: int) -> dict[str, str]:
    """The files ``mocha mvs`` writes for one reference view."""
    return {"depth": os.path.join(out, "depth_est", f"{view:08d}.pfm"),
            "confidence": os.path.join(out, "confidence", f"{view:08d}.pfm"),
            "depth_png": os.path.join(out, "depth_png", f"{view:08d}.png"),
            "confidence_png": os.path.join(out, "confidence_png", f"{view:08d}.png"),
            "cam": os.path.join(out, "cams", f"{view:08d}_cam.txt")}


def target_size(width: int, height: int, image_size: str | None, max_size: int | None, where: str):
    """(W, H) to resize to, or None to keep the files' size; raises on sizes that cannot run."""
    from mocha_mvs.errors import MochaInputError

    if image_size is not None and max_size is not None:
        raise MochaInputError("give --image-size or --max-size, not both")
    if image_size is not None:
        try:
            w, h = (int(s) for s in image_size.lower().split("x"))
        except ValueError:
            raise MochaInputError(f"--image-size {image_size!r}: expected WxH, e.g. 1600x1152") from None
    elif max_size is not None:
        scale = min(1.0, max_size / max(width, height))
        w = int(width * scale) // DIVISOR * DIVISOR
        h = int(height * scale) // DIVISOR * DIVISOR
    else:
        w, h = width, height
    if w < DIVISOR or h < DIVISOR or w % DIVISOR or h % DIVISOR:
        hint = "" if image_size or max_size else \
            " (resize with --image-size WxH, e.g. 1600x1152 for DTU, or --max-size N)"
        raise MochaInputError(f"{where}: image size {w}x{h} is not a multiple of {DIVISOR}{hint}")
    return None if (w, h) == (width, height) else (w, h)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch
    from tqdm import tqdm

    from mocha_mvs.api import load_model
    from mocha_mvs.commands.stereo import disparity_to_colour
    from mocha_mvs.data.dtu import MVSTestDataset
    from mocha_mvs.errors import MochaInputError
    from mocha_mvs.io.cams import CamFile, DepthLine, write_cam
    from mocha_mvs.io.images import image_size, write_image
    from mocha_mvs.io.pfm import write_pfm
    from mocha_mvs.io.train_scan import open_scan

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.iters is not None and args.iters < 1:
        raise MochaInputError(f"--iters must be >= 1, got {args.iters}")
    if args.views < 2:
        raise MochaInputError(f"--views must be >= 2 (a reference and a source), got {args.views}")
    layout = open_scan(args.scan_dir, train_scan=args.train_scan, light=args.light, cam_dir=args.cam_dir,
                       intrinsics_scale=args.intrinsics_scale)
    model = load_model(args.weights, expect_head="mocha_mvs")
    dataset = MVSTestDataset([layout], num_views=args.views, ref_views=args.ref_views,
                             pixel_center=model.config.k_scaling == "pixel_center", num_depths=args.num_depths,
                             interval_scale=args.interval_scale)
    scan = dataset.scans[0]
    if args.ref_views is not None:
        unknown = sorted(set(args.ref_views) - set(scan.pairs.refs))
        if unknown:
            raise MochaInputError(f"{args.scan_dir}/pair.txt: no reference view {unknown[0]} (--ref-views)")
    if len(dataset) == 0:
        raise MochaInputError(f"{args.scan_dir}: no reference view to run")
    w0, h0 = image_size(scan.images[dataset.metas[0][1]])
    dataset.image_size = target_size(w0, h0, args.image_size, args.max_size, scan.images[dataset.metas[0][1]])

    todo = [i for i, (_, ref, _) in enumerate(dataset.metas)
            if not all(os.path.isfile(p) for p in output_paths(args.out, ref).values())]
    skipped = len(dataset) - len(todo)
    bar = tqdm(todo, desc="mocha mvs", unit="view", disable=args.no_progress)
    for i in bar:
        item = dataset[i]
        ref = int(item["view_ids"][0])
        bar.set_postfix(view=ref)
        with torch.inference_mode():
            out = model(item["images"][None], item["intrinsics"][None], item["cam_T_world"][None],
                        item["depth_min"][None].double(), item["depth_max"][None].double(), iters=args.iters)
        depth = out["depth"][0, 0].numpy()
        conf = out["confidence"][0, 0].numpy()
        lo, hi = float(item["depth_min"]), float(item["depth_max"])
        paths = output_paths(args.out, ref)
        write_pfm(paths["depth"], depth)
        write_pfm(paths["confidence"], conf)
        write_image(paths["depth_png"], disparity_to_colour(np.where(depth > 0, depth, np.nan), lo, hi))
        write_image(paths["confidence_png"], disparity_to_colour(conf, 0.0, 1.0))
        write_cam(paths["cam"], CamFile(K=item["intrinsics"][0].double().numpy(),
                                        cam_T_world=item["cam_T_world"][0].double().numpy(),
                                        depth_line=DepthLine.MIN_MAX, depth_min=lo, depth_max=hi))
    size = dataset.image_size or (w0, h0)
    print(f"{args.out}: {len(todo)} depth maps at {size[0]}x{size[1]} ({args.views} views, "
          f"{args.iters or model.config.iters} iterations), {skipped} already done")
    return 0
