"""Issue 27's real-photo quality figures of a fused cloud on a DTU-layout scan with object masks.

Reads ``SCAN_DIR/cams/VVVVVVVV_cam.txt`` and ``SCAN_DIR/masks/VVVVVVVV.png`` (the cameras at the
masks' size) and prints, one line each, what :func:`mocha_mvs.evaluation.mask_quality.mask_quality`
returns: the share of points inside the masks of all views that see them, the speckle share, the
point count and how many points no view sees. Evaluation only: never choose a model or setting by it.

    python tools/real_quality.py SCAN_DIR CLOUD.ply [--views 2 3 4 ...]

Without ``--views`` every view with both a camera and a mask is used. Pass the views that took no
part in the reconstruction to measure against independent masks (as tests/test_real_data.py does).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan_dir", type=Path, help="DTU-layout scan: cams/ and masks/")
    ap.add_argument("cloud", type=Path, help="the fused cloud (.ply)")
    ap.add_argument("--views", type=int, nargs="+", help="view ids to measure against (default: all with a mask)")
    args = ap.parse_args(argv)

    from mocha_mvs.errors import MochaError
    from mocha_mvs.evaluation.mask_quality import mask_quality
    from mocha_mvs.io.cams import read_cam
    from mocha_mvs.io.images import read_mask
    from mocha_mvs.io.ply import read_ply

    try:
        cams_dir, masks_dir = args.scan_dir / "cams", args.scan_dir / "masks"
        if not cams_dir.is_dir() or not masks_dir.is_dir():
            raise MochaError(f"{args.scan_dir}: needs cams/ and masks/ folders (DTU layout)")
        views = args.views
        if views is None:
            views = sorted(int(p.stem) for p in masks_dir.glob("*.png")
                           if p.stem.isdigit() and (cams_dir / f"{p.stem}_cam.txt").is_file())
            if not views:
                raise MochaError(f"{args.scan_dir}: no view has both cams/VVVVVVVV_cam.txt and masks/VVVVVVVV.png")
        cams, masks = [], []
        for v in views:
            cam_path, mask_path = cams_dir / f"{v:08d}_cam.txt", masks_dir / f"{v:08d}.png"
            if not mask_path.is_file():
                raise MochaError(f"view {v}: no mask {mask_path}")
            cams.append(read_cam(cam_path))
            masks.append(read_mask(mask_path))
        xyz = read_ply(args.cloud).xyz
        q = mask_quality(xyz, cams, masks)
    except (MochaError, ValueError, OSError) as e:
        print(f"real_quality: error: {e}", file=sys.stderr)
        return 2
    print(f"views: {len(views)}")
    print(f"inside_all: {q['inside_all']:.2f} % of seen points inside the masks of all views that see them")
    print(f"speckle: {q['speckle']:.2f} % of seen points outside the masks of > 10 % of the views that see them")
    print(f"points: {q['n_points']}")
    print(f"unseen: {q['n_unseen']} points no view sees")
    return 0


if __name__ == "__main__":
    sys.exit(main())
