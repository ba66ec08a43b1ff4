"""Images and masks through OpenCV, always returned in RGB order.

OpenCV decodes to BGR; every function here converts at the boundary so no other module ever sees
BGR data.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_write_bytes

__all__ = ["read_image", "read_mask", "write_image", "image_size"]


def _imread(path: str, what: str) -> np.ndarray:
    """The file as OpenCV decodes it, unchanged (channels BGR(A), its own bit depth); ``what`` is
    "image" or "mask", for the messages."""
    if not os.path.isfile(path):
        raise MochaInputError(f"{path}: {what} not found")
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        kind = "an image" if what == "image" else "a mask image"
        raise MochaFormatError(path, f"OpenCV cannot decode this file as {kind}")
    return img


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read a colour image.

    Returns:
        H x W x 3 uint8 RGB (grey images are replicated to 3 channels, alpha is dropped; 16-bit
        images are scaled to 8 bits).
    """
    path = os.fspath(path)
    img = _imread(path, "image")
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    if img.dtype != np.uint8:
        raise MochaFormatError(path, f"expected an 8-bit or 16-bit image, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: str | os.PathLike, threshold: int = 127) -> np.ndarray:
    """Read a mask image as H x W bool (``value > threshold`` on the first channel)."""
    path = os.fspath(path)
    img = _imread(path, "mask")
    if img.ndim == 3:
        img = img[:, :, 0]
    return img > threshold


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file."""
    h, w = read_image(path).shape[:2]
    return w, h


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an H x W (grey) or H x W x 3 (RGB) uint8 or uint16 image atomically; format from the suffix."""
    path = os.fspath(path)
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim != 2:
        raise MochaInputError(f"{path}: expected an H x W or H x W x 3 image, got shape {image.shape}")
    ext = os.path.splitext(path)[1].lower() or ".png"
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise MochaInputError(f"{path}: OpenCV cannot encode an image with suffix {ext!r}")
    atomic_write_bytes(path, buf.tobytes())
