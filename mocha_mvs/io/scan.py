"""An MVSNet-format test scan: ``images/``, ``cams/`` (or ``cams_1/``) and ``pair.txt``.

Reading a scan checks what the upstream loaders never check: that every listed view has an image
and a camera file, that the pair file only names existing views, and that each image has the size
its K was made for (a full-resolution 1600x1200 K used with a 400x300 image is the classic silent
failure).
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass, field

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.cams import CamFile, DepthLine, read_cam
from mocha_mvs.io.images import image_size
from mocha_mvs.io.pairs import ViewPairs, read_pair

__all__ = ["ScanLayout", "find_scan", "scan_images", "check_image_matches_K", "IMAGE_EXTENSIONS"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
_VIEW_FILE = re.compile(r"^(\d+)(_cam)?\.\w+$")


@dataclass
class ScanLayout:
    """Paths of one MVSNet-format scan, indexed by view id.

    Attributes:
        root: the scan folder.
        images: view id -> image path.
        cams: view id -> camera file path.
        pairs: the parsed ``pair.txt``.
        cam_dir: the camera folder used (``cams`` or ``cams_1``).
        intrinsics_scale: the files' K times this is K of the images (4 for the 1/4-resolution K of
            DTU training roots, see :mod:`mocha_mvs.io.train_scan`; 1 for test scans).
    """

    root: str
    images: dict[int, str]
    cams: dict[int, str]
    pairs: ViewPairs
    cam_dir: str = "cams"
    intrinsics_scale: float = 1.0
    _cam_cache: dict[int, CamFile] = field(default_factory=dict, repr=False)

    @property
    def view_ids(self) -> list[int]:
        """Sorted ids of the views that have both an image and a camera."""
        return sorted(self.images)

    def camera(self, view: int, expect_depth_line: DepthLine | str | None = None) -> CamFile:
        """The parsed camera of ``view`` (cached)."""
        if view not in self.cams:
            raise MochaInputError(f"{self.root}: view {view} has no camera file in {self.cam_dir}/")
        if view not in self._cam_cache:
            cam = read_cam(self.cams[view])
            if self.intrinsics_scale != 1.0:
                # Plain multiplication: the 1/4-resolution training K were made by plain division.
                K = cam.K.copy()
                K[:2] *= self.intrinsics_scale
                cam = dataclasses.replace(cam, K=K)
            self._cam_cache[view] = cam
        cam = self._cam_cache[view]
        if expect_depth_line is not None:
            read_cam(self.cams[view], expect_depth_line=expect_depth_line)
        return cam


def check_image_matches_K(image_path: str, cam_path: str, K, width: int, height: int) -> None:
    """Raise unless the principal point lies inside the ``width x height`` image.

    The principal point of a real camera lies near the image centre, so a K made for another
    resolution (e.g. the 1600x1200 DTU K, cx = 823, with a 400x300 image) puts it outside.
    """
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0.0 < cx < width and 0.0 < cy < height):
        raise MochaFormatError(
            cam_path, f"K has its principal point at ({cx:.1f}, {cy:.1f}), outside the {width}x{height} image "
            f"{os.path.basename(image_path)}: K is for another image size (scale K with "
            "mocha_core.geometry.scale_intrinsics)")


def _index_folder(folder: str, suffix: str, exts: tuple[str, ...]) -> dict[int, str]:
    out: dict[int, str] = {}
    for name in sorted(os.listdir(folder)):
        m = _VIEW_FILE.match(name)
        if not m or not name.lower().endswith(exts) or (suffix == "_cam") != bool(m.group(2)):
            continue
        view = int(m.group(1))
        if view in out:
            raise MochaInputError(f"{folder}: two files for view {view}: {os.path.basename(out[view])}, {name}")
        out[view] = os.path.join(folder, name)
    return out


def scan_images(root: str | os.PathLike) -> dict[int, str]:
    """Every image of ``root/images/`` by view id, whether or not it has a camera (:func:`find_scan`'s
    layout keeps only the views with both).

    Raises:
        MochaInputError: no ``images/`` folder, or two files for one view.
    """
    image_dir = os.path.join(os.fspath(root), "images")
    if not os.path.isdir(image_dir):
        raise MochaInputError(f"{os.fspath(root)}: expected an images/ folder")
    return _index_folder(image_dir, "", IMAGE_EXTENSIONS)


def find_scan(root: str | os.PathLike, cam_dir: str | None = None, check_sizes: bool = True,
              pair_path: str | os.PathLike | None = None) -> ScanLayout:
    """Index and validate an MVSNet-format scan folder.

    Args:
        root: folder with ``images/``, ``cams/`` (or ``cams_1/``) and ``pair.txt``.
        cam_dir: camera folder name; by default ``cams`` if present, else ``cams_1``.
        check_sizes: read every image header and camera to check K against the image size.
        pair_path: the pair file, by default ``root/pair.txt``.

    Raises:
        MochaInputError: a missing folder or file, or views without an image or camera.
        MochaFormatError: a malformed camera or pair file, or an image size that does not match K.
    """
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise MochaInputError(f"{root}: scan folder not found")
    image_dir = os.path.join(root, "images")
    if not os.path.isdir(image_dir):
        raise MochaInputError(f"{root}: expected an images/ folder")
    if cam_dir is None:
        cam_dir = next((c for c in ("cams", "cams_1") if os.path.isdir(os.path.join(root, c))), None)
        if cam_dir is None:
            raise MochaInputError(f"{root}: expected a cams/ or cams_1/ folder")
    elif not os.path.isdir(os.path.join(root, cam_dir)):
        raise MochaInputError(f"{root}: camera folder {cam_dir}/ not found")
    images = _index_folder(image_dir, "", IMAGE_EXTENSIONS)
    cams = _index_folder(os.path.join(root, cam_dir), "_cam", (".txt",))
    if not images:
        raise MochaInputError(f"{image_dir}: no images named like 00000000.png or 00000000.jpg")
    pair_path = os.path.join(root, "pair.txt") if pair_path is None else os.fspath(pair_path)
    pairs = read_pair(pair_path)
    needed = set(pairs.refs).union(*map(set, pairs.sources))
    missing_img = sorted(needed - set(images))
    if missing_img:
        raise MochaInputError(f"{pair_path}: views {missing_img[:10]} have no image in {image_dir}")
    missing_cam = sorted(needed - set(cams))
    if missing_cam:
        raise MochaInputError(f"{pair_path}: views {missing_cam[:10]} have no camera in {os.path.join(root, cam_dir)}")
    layout = ScanLayout(root=root, images={v: images[v] for v in images if v in cams},
                        cams={v: cams[v] for v in cams if v in images}, pairs=pairs, cam_dir=cam_dir)
    if check_sizes:
        for v in layout.view_ids:
            w, h = image_size(layout.images[v])
            check_image_matches_K(layout.images[v], layout.cams[v], layout.camera(v).K, w, h)
    return layout
