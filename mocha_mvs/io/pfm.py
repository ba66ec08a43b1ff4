"""PFM images (depth maps, disparities, confidences).

Format: ``Pf`` (1 channel) or ``PF`` (3 channels), then ``width height``, then a scale whose sign
gives the byte order (negative = little endian), then float32 rows stored **bottom to top**.
Arrays here are always top-to-bottom (row 0 = image top), H x W or H x W x 3 float32.
"""

from __future__ import annotations

import os

import numpy as np

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_open

__all__ = ["read_pfm", "write_pfm"]


def _read_header_line(f, path: str, lineno: int, what: str) -> str:
    raw = f.readline(256)
    if not raw.endswith(b"\n"):
        raise MochaFormatError(path, f"bad PFM header: expected {what} on a line of its own", lineno)
    try:
        return raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise MochaFormatError(path, f"bad PFM header: expected {what}, got binary data", lineno) from None


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file.

    Returns:
        H x W (``Pf``) or H x W x 3 (``PF``) float32 array, row 0 at the top, native byte order.

    Raises:
        MochaInputError: the file does not exist.
        MochaFormatError: a bad magic, size or scale line, or a raster of the wrong length.
    """
    path = os.fspath(path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise MochaInputError(f"{path}: PFM file not found") from None
    with f:
        magic = _read_header_line(f, path, 1, "'PF' or 'Pf'")
        if magic not in ("PF", "Pf"):
            raise MochaFormatError(path, f"bad PFM header: expected 'PF' or 'Pf', got {magic[:16]!r}", 1)
        channels = 3 if magic == "PF" else 1
        dims = _read_header_line(f, path, 2, "'<width> <height>'").split()
        try:
            width, height = (int(v) for v in dims)
        except ValueError:
            raise MochaFormatError(path, f"bad PFM header: expected '<width> <height>', got {' '.join(dims)!r}",
                                   2) from None
        if width <= 0 or height <= 0:
            raise MochaFormatError(path, f"bad PFM header: non-positive size {width} x {height}", 2)
        scale_text = _read_header_line(f, path, 3, "the scale (negative = little endian)")
        try:
            scale = float(scale_text)
        except ValueError:
            raise MochaFormatError(path, f"bad PFM header: expected a scale number, got {scale_text!r}", 3) from None
        if scale == 0 or not np.isfinite(scale):
            raise MochaFormatError(path, f"bad PFM header: the scale must be a non-zero number, got {scale_text!r}", 3)
        dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
        expected = width * height * channels
        data = np.frombuffer(f.read(), dtype=dtype)
    if data.size != expected:
        raise MochaFormatError(path, f"raster holds {data.size} floats, expected {width} x {height} x {channels} "
                               f"= {expected} (truncated file?)")
    shape = (height, width, 3) if channels == 3 else (height, width)
    # Rows are stored bottom to top.
    return np.ascontiguousarray(np.flipud(data.reshape(shape)).astype(np.float32))


def write_pfm(path: str | os.PathLike, image: np.ndarray, little_endian: bool = True) -> None:
    """Write an H x W or H x W x 3 array as PFM, atomically.

    Args:
        path: output file.
        image: values are cast to float32; row 0 is the image top.
        little_endian: byte order of the raster (upstream codes all write little endian, scale -1).
    """
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise MochaInputError(f"{os.fspath(path)}: PFM holds H x W or H x W x 3 data, got shape {image.shape}")
    magic = b"PF\n" if image.ndim == 3 else b"Pf\n"
    height, width = image.shape[:2]
    dtype = np.dtype("<f4") if little_endian else np.dtype(">f4")
    raster = np.ascontiguousarray(np.flipud(image).astype(dtype))
    scale = b"-1.0\n" if little_endian else b"1.0\n"
    with atomic_open(path, "wb") as f:
        f.write(magic + f"{width} {height}\n".encode("ascii") + scale)
        f.write(raster.tobytes())
