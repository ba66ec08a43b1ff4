"""One scan of a DTU *training* root read as a :class:`~mocha_mvs.io.scan.ScanLayout`.

A training root holds every scan side by side (``Rectified/scan{N}_train/rect_{view+1:03d}_{light}_r5000.png``
images, one shared pair file, and cameras in one of several folders), so a scan is named by the root,
its number and a light. The camera folder decides the intrinsics' resolution, and that is the trap:

* ``Cameras_1/scan{N}_train/`` (IterMVS / IGEV-MVS per-scan cams), ``Cameras_1/train/`` (PatchmatchNet)
  and ``Cameras/train/`` (MVSNet ``dtu_training``) carry K for 160x128, a quarter of the 640x512
  images: K is multiplied by 4, as every upstream loader does.
* ``Cameras/`` itself holds cams whose K is at the images' own size (``mocha synth`` writes these; in
  MVSNet's ``dtu_training`` the same folder holds the 1600x1200 originals, which do not fit the
  640x512 images and are refused).

The first folder of that list that exists is used, unless ``cam_dir`` names one. Because a 160x128 K
read at scale 1 still puts the principal point inside a 640x512 image, the usual "principal point
inside the image" test cannot catch a wrong scale here; a training K must put it in the middle half
of the image (DTU: within 2 % of the centre).
"""

from __future__ import annotations

import os

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.images import image_size
from mocha_mvs.io.pairs import read_pair
from mocha_mvs.io.scan import ScanLayout, check_image_matches_K, find_scan

__all__ = ["is_training_root", "find_training_scan", "open_scan", "IMAGE_PATTERN", "CAMERA_FOLDERS"]

IMAGE_PATTERN = "Rectified/scan{scan}_train/rect_{view1:03d}_{light}_r5000.png"

#: (camera folder, pair file, intrinsics scale), in the order they are looked for.
CAMERA_FOLDERS = (
    ("Cameras_1/scan{scan}_train", "Cameras_1/pair.txt", 4.0),
    ("Cameras_1/train", "Cameras_1/pair.txt", 4.0),
    ("Cameras/train", "Cameras/pair.txt", 4.0),
    ("Cameras", "Cameras/pair.txt", 1.0),
)


def is_training_root(root: str | os.PathLike) -> bool:
    """True for a folder laid out as a DTU training root (``Rectified/`` and no ``images/``)."""
    root = os.fspath(root)
    return os.path.isdir(os.path.join(root, "Rectified")) and not os.path.isdir(os.path.join(root, "images"))


def _check_centred(image_path: str, cam_path: str, K, width: int, height: int, scale: float) -> None:
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if abs(cx - width / 2) > width / 4 or abs(cy - height / 2) > height / 4:
        raise MochaFormatError(
            cam_path, f"K (times {scale:g}) puts the principal point at ({cx:.1f}, {cy:.1f}), far from the centre "
            f"of the {width}x{height} image {os.path.basename(image_path)}: the camera folder is for another "
            "image size (pass --cam-dir and --intrinsics-scale)")


def find_training_scan(root: str | os.PathLike, scan: int, light: int = 3, cam_dir: str | None = None,
                       intrinsics_scale: float | None = None, pair_path: str | os.PathLike | None = None,
                       check_sizes: bool = True) -> ScanLayout:
    """Index scan ``scan`` of a DTU training root at one light.

    Args:
        root: the training root (``Rectified/``, ``Cameras/`` or ``Cameras_1/``).
        scan: the scan number (``Rectified/scan{scan}_train``).
        light: light index 0..6 (3, all lights on, is the DTU test setting).
        cam_dir: camera folder relative to the root, may contain ``{scan}``; default: the first of
            :data:`CAMERA_FOLDERS` that exists.
        intrinsics_scale: K factor; default: the one :data:`CAMERA_FOLDERS` gives the folder (4 for the
            ``train`` folders, else 1).
        pair_path: the pair file; default: the folder's (``Cameras_1/pair.txt`` or ``Cameras/pair.txt``).
        check_sizes: check every image against its scaled K.

    Raises:
        MochaInputError: no such root, scan, light or camera folder; views without an image or camera.
        MochaFormatError: malformed cameras or pair file, or a K for another image size.
    """
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise MochaInputError(f"{root}: DTU training root not found")
    if not 0 <= light <= 6:
        raise MochaInputError(f"--light must be 0..6 (DTU's 7 lighting conditions), got {light}")
    image_dir = os.path.join(root, os.path.dirname(IMAGE_PATTERN.format(scan=scan, view1=1, light=light)))
    if not os.path.isdir(image_dir):
        raise MochaInputError(f"{root}: scan {scan} has no image folder {os.path.relpath(image_dir, root)}/")
    known = {c: (p, s) for c, p, s in CAMERA_FOLDERS}
    if cam_dir is None:
        cam_dir = next((c for c, _, _ in CAMERA_FOLDERS if os.path.isdir(os.path.join(root, c.format(scan=scan)))),
                       None)
        if cam_dir is None:
            raise MochaInputError(f"{root}: no camera folder (looked for "
                                  f"{', '.join(c.format(scan=scan) + '/' for c, _, _ in CAMERA_FOLDERS)})")
    default_pair, default_scale = known.get(cam_dir, (os.path.join(os.path.dirname(cam_dir) or ".", "pair.txt"), 1.0))
    scale = default_scale if intrinsics_scale is None else float(intrinsics_scale)
    cam_folder = os.path.join(root, cam_dir.format(scan=scan))
    if not os.path.isdir(cam_folder):
        raise MochaInputError(f"{root}: camera folder {cam_dir.format(scan=scan)}/ not found")
    pair_path = os.path.join(root, default_pair) if pair_path is None else os.fspath(pair_path)
    pairs = read_pair(pair_path)
    views = sorted(set(pairs.refs).union(*map(set, pairs.sources)))
    images = {v: os.path.join(root, IMAGE_PATTERN.format(scan=scan, view1=v + 1, light=light)) for v in views}
    cams = {v: os.path.join(cam_folder, f"{v:08d}_cam.txt") for v in views}
    for what, paths in (("image", images), ("camera", cams)):
        missing = [v for v in views if not os.path.isfile(paths[v])]
        if missing:
            raise MochaInputError(f"{pair_path}: views {missing[:10]} have no {what} (e.g. {paths[missing[0]]} "
                                  "does not exist)")
    layout = ScanLayout(root=root, images=images, cams=cams, pairs=pairs, cam_dir=cam_dir.format(scan=scan),
                        intrinsics_scale=scale)
    if check_sizes:
        for v in views:
            w, h = image_size(images[v])
            K = layout.camera(v).K
            check_image_matches_K(images[v], cams[v], K, w, h)
            _check_centred(images[v], cams[v], K, w, h, scale)
    return layout


def open_scan(scan_dir: str | os.PathLike, train_scan: int | None = None, light: int = 3,
              cam_dir: str | None = None, intrinsics_scale: float | None = None,
              pair_path: str | os.PathLike | None = None, check_sizes: bool = True) -> ScanLayout:
    """A test scan folder, or scan ``train_scan`` of a training root, whichever ``scan_dir`` is.

    Raises:
        MochaInputError: a training root without ``train_scan``, or ``train_scan`` for a test scan.
    """
    if train_scan is None:
        if is_training_root(scan_dir):
            raise MochaInputError(f"{os.fspath(scan_dir)}: this is a DTU training root (Rectified/, no images/): "
                                  "pass --train-scan N to pick scan N")
        if intrinsics_scale not in (None, 1.0):
            raise MochaInputError("--intrinsics-scale applies to a training root (--train-scan) only")
        return find_scan(scan_dir, cam_dir=cam_dir, check_sizes=check_sizes, pair_path=pair_path)
    if os.path.isdir(os.path.join(os.fspath(scan_dir), "images")):
        raise MochaInputError(f"{os.fspath(scan_dir)}: --train-scan needs a DTU training root (Rectified/, "
                              "Cameras/), this is a test scan folder (images/)")
    return find_training_scan(scan_dir, train_scan, light=light, cam_dir=cam_dir, intrinsics_scale=intrinsics_scale,
                              pair_path=pair_path, check_sizes=check_sizes)
