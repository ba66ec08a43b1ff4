"""COLMAP camera models as OpenCV ones, and undistortion to a pinhole camera.

A scan holds pinhole cameras only (the warps of ``mocha mvs`` and ``mocha fuse`` know no
distortion). The COLMAP models below are exactly OpenCV's perspective model (``cv2.projectPoints``,
coefficients ``k1 k2 p1 p2 [k3 k4 k5 k6]``) or its fisheye model (``cv2.fisheye``, ``k1..k4`` on the
angle): ``tests/test_colmap_import.py`` checks each projection against pycolmap's to 1e-9 px. Others
(FOV, thin-prism, division, EUCM, equirectangular) are refused with the COLMAP command that
undistorts them.

What the undistorted camera is: the image keeps its size, and K becomes OpenCV's optimal new camera
matrix for that size with ``alpha = 0`` (``cv2.getOptimalNewCameraMatrix``; for the fisheyes
``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify`` with ``balance = 0``), i.e. focal lengths
and principal point chosen so that every output pixel samples inside the input image (as far as
OpenCV's sampling of the border tells): no blank border, at the price of a zoom (barrel distortion)
that drops part of the field of view. The images are resampled bilinearly (``cv2.remap``, border
pixels replicated).

This is not what COLMAP's ``image_undistorter`` does. COLMAP keeps the distorted camera's focal
lengths and changes the image size instead: each side is scaled by the factor that leaves no blank
pixel (its default ``blank_pixels = 0``; clamped to ``min_scale`` 0.2 .. ``max_scale`` 2), and the
principal point is scaled with it. Both leave no blank pixel, but the images and K differ, so a scan
imported from COLMAP's undistorted output (what ``mocha sfm`` does) and one undistorted here from the
same distorted model are not the same files. K here is in this project's
pixel-centre convention (COLMAP's minus 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mocha_mvs.errors import MochaInputError
from mocha_mvs.io.colmap import ColmapCamera

__all__ = ["PINHOLE_MODELS", "UNDISTORTABLE_MODELS", "Undistortion", "plan_undistortion", "undistort_image"]

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")

# COLMAP model -> (OpenCV model, distortion coefficients from COLMAP's parameter list).
_OPENCV = {
    "SIMPLE_RADIAL": ("perspective", lambda p: [p[3], 0.0, 0.0, 0.0]),
    "RADIAL": ("perspective", lambda p: [p[3], p[4], 0.0, 0.0]),
    "OPENCV": ("perspective", lambda p: list(p[4:8])),
    "FULL_OPENCV": ("perspective", lambda p: list(p[4:12])),
    "OPENCV_FISHEYE": ("fisheye", lambda p: list(p[4:8])),
    "SIMPLE_RADIAL_FISHEYE": ("fisheye", lambda p: [p[3], 0.0, 0.0, 0.0]),
    "RADIAL_FISHEYE": ("fisheye", lambda p: [p[3], p[4], 0.0, 0.0]),
    "SIMPLE_FISHEYE": ("fisheye", lambda p: [0.0, 0.0, 0.0, 0.0]),
    "FISHEYE": ("fisheye", lambda p: [0.0, 0.0, 0.0, 0.0]),
}
UNDISTORTABLE_MODELS = tuple(_OPENCV)


@dataclass(frozen=True)
class Undistortion:
    """How to turn one camera's images into pinhole images of the same size.

    Attributes:
        kind: ``perspective`` or ``fisheye`` (which OpenCV model the COLMAP one is).
        K: 3 x 3 intrinsics of the distorted camera (pixel-centre convention).
        dist: the OpenCV distortion coefficients.
        new_K: 3 x 3 intrinsics of the undistorted pinhole camera (pixel-centre convention).
        size: (width, height), the same before and after.
    """

    kind: str
    K: np.ndarray
    dist: np.ndarray
    new_K: np.ndarray
    size: tuple[int, int]

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """N x 2 distorted pixel coordinates (pixel centres) of N x 3 camera-frame points."""
        X = np.asarray(X_cam, dtype=np.float64).reshape(1, -1, 3)
        if self.kind == "fisheye":
            uv, _ = cv2.fisheye.projectPoints(X, np.zeros(3), np.zeros(3), self.K, self.dist)
        else:
            uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """The two float32 H x W maps of ``cv2.remap``: for each undistorted pixel, where to sample."""
        if self.kind == "fisheye":
            return cv2.fisheye.initUndistortRectifyMap(self.K, self.dist, np.eye(3), self.new_K, self.size,
                                                       cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(self.K, self.dist, np.eye(3), self.new_K, self.size, cv2.CV_32FC1)


def plan_undistortion(camera: ColmapCamera, cameras_file: str) -> Undistortion | None:
    """The undistortion of ``camera``, or None for a pinhole camera (nothing to do).

    Raises:
        MochaInputError: a model OpenCV cannot undistort, naming ``cameras_file`` and how to undistort
            it with COLMAP.
    """
    if camera.model in PINHOLE_MODELS:
        return None
    if camera.model not in _OPENCV:
        raise MochaInputError(
            f"{cameras_file}: camera {camera.camera_id} uses the {camera.model} model, which colmap-import cannot "
            f"undistort (it undistorts {', '.join(PINHOLE_MODELS + UNDISTORTABLE_MODELS)}); undistort with COLMAP "
            "first: colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path DENSE, then "
            "import DENSE/sparse and DENSE/images")
    kind, coeffs = _OPENCV[camera.model]
    K = camera.pinhole_K()
    dist = np.asarray(coeffs(camera.params), dtype=np.float64)
    size = (camera.width, camera.height)
    if kind == "fisheye":
        new_K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, dist, size, np.eye(3), balance=0.0)
    else:
        new_K, _ = cv2.getOptimalNewCameraMatrix(K, dist, size, 0.0, size)
    new_K = np.asarray(new_K, dtype=np.float64)
    if not (np.all(np.isfinite(new_K)) and new_K[0, 0] > 0 and new_K[1, 1] > 0):
        raise MochaInputError(f"{cameras_file}: camera {camera.camera_id} ({camera.model}, parameters "
                              f"{np.round(camera.params, 6).tolist()}): OpenCV finds no valid undistorted camera; "
                              "undistort with COLMAP's image_undistorter instead")
    return Undistortion(kind=kind, K=K, dist=dist, new_K=new_K, size=size)


def undistort_image(image: np.ndarray, undistortion: Undistortion,
                    maps: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The H x W x 3 uint8 image as the pinhole camera ``undistortion.new_K`` sees it (bilinear).

    ``maps`` (from :meth:`Undistortion.maps`) can be passed to reuse them for every image of a camera.
    """
    map_x, map_y = undistortion.maps() if maps is None else maps
    return cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
