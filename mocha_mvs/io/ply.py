"""PLY point clouds (and triangle meshes, for the DTU evaluator's surface mode): read through plyfile, written directly.

plyfile is imported by :func:`read_ply` alone, not with this module: writing needs no plyfile, and
``mocha_mvs.io`` (hence the trainer, ``mocha train`` and the device check) must import on the GPU
machine, which has no plyfile.

Written clouds are binary little endian with ``x y z`` float32, optional ``nx ny nz`` float32,
``red green blue`` uint8 and ``confidence`` float32: the layout MeshLab, Open3D and CloudCompare
open, and the one the official DTU reader takes. Reading and writing go through numpy structured
arrays, never a per-point Python loop.

Writing is one header and one ``write`` of a packed structured array (no per-property copies
inside plyfile): :func:`point_buffer` allocates the ``x y z red green blue`` records that fusion
fills in place, and :func:`write_points` writes them without another copy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_open

__all__ = ["PointCloud", "read_ply", "write_ply", "POINT_RECORD", "point_buffer", "write_points", "PointStream"]


@dataclass
class PointCloud:
    """A point cloud, optionally with per-point attributes and triangles.

    Attributes:
        xyz: N x 3 float32 (float64 if the file stored doubles) positions.
        rgb: N x 3 uint8 colours, or None.
        normals: N x 3 float32, or None.
        confidence: N float32, or None.
        faces: F x 3 int64 vertex indices of triangles (meshes only), or None.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    normals: np.ndarray | None = None
    confidence: np.ndarray | None = None
    faces: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def _stack(vertex: np.ndarray, names: tuple[str, ...], dtype=None) -> np.ndarray | None:
    if not all(n in vertex.dtype.names for n in names):
        return None
    out = np.stack([vertex[n] for n in names], axis=1)
    return out if dtype is None else out.astype(dtype)


def _plyfile(path: str):
    """The plyfile module, or a one-line :class:`MochaInputError` naming ``path`` and the missing package."""
    try:
        import plyfile
    except ImportError:
        raise MochaInputError(f"{path}: reading a PLY file needs plyfile, which is not installed "
                              "(pip install plyfile)") from None
    return plyfile


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read a PLY file (binary or ASCII) into a :class:`PointCloud`.

    Raises:
        MochaInputError: the file does not exist, or plyfile is not installed.
        MochaFormatError: not a PLY, no ``vertex`` element, no ``x y z`` properties, or truncated.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MochaInputError(f"{path}: PLY file not found")
    plyfile = _plyfile(path)
    try:
        ply = plyfile.PlyData.read(path)
    except (plyfile.PlyParseError, plyfile.PlyHeaderParseError, ValueError, EOFError, UnicodeDecodeError) as e:
        raise MochaFormatError(path, f"not a readable PLY file ({type(e).__name__}: {e})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise MochaFormatError(path, f"expected a 'vertex' element, found elements {names}")
    vertex = ply["vertex"].data
    xyz = _stack(vertex, ("x", "y", "z"))
    if xyz is None:
        raise MochaFormatError(path, f"expected vertex properties x y z, found {list(vertex.dtype.names)}")
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float32)
    rgb = _stack(vertex, ("red", "green", "blue"))
    if rgb is None:
        rgb = _stack(vertex, ("r", "g", "b"))
    if rgb is not None and rgb.dtype != np.uint8:
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    normals = _stack(vertex, ("nx", "ny", "nz"), np.float32)
    confidence = vertex["confidence"].astype(np.float32) if "confidence" in vertex.dtype.names else None
    faces = None
    if "face" in names and len(ply["face"].data) > 0:
        face = ply["face"].data
        key = "vertex_indices" if "vertex_indices" in face.dtype.names else face.dtype.names[0]
        lists = face[key]
        lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        if not np.all(lengths == 3):
            raise MochaFormatError(path, "only triangle faces are supported")
        faces = np.stack(lists).astype(np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(xyz)):
            raise MochaFormatError(path, "a face refers to a vertex index out of range")
    return PointCloud(xyz=np.ascontiguousarray(xyz), rgb=rgb, normals=normals, confidence=confidence, faces=faces)


_PLY_TYPES = {np.dtype("<f4"): "float", np.dtype("u1"): "uchar", np.dtype("<f8"): "double", np.dtype("<i4"): "int"}


# A coloured PLY vertex: 15 packed bytes, fields ``xyz`` (3 float32) and ``rgb`` (3 uint8).
POINT_RECORD = np.dtype([("xyz", "<f4", (3,)), ("rgb", "u1", (3,))])


def point_buffer(n: int) -> np.ndarray:
    """n :data:`POINT_RECORD` records.

    ``buffer["xyz"]`` and ``buffer["rgb"]`` are N x 3 views to fill; :func:`write_points` writes the
    records as they are. ``np.empty``: pages become resident only where written.
    """
    return np.empty(n, dtype=POINT_RECORD)


def _properties(vertex: np.ndarray, path: str) -> list[tuple[str, np.dtype]]:
    """PLY (name, dtype) of each scalar in a record of ``vertex``, in byte order."""
    names = {"xyz": ("x", "y", "z"), "rgb": ("red", "green", "blue"), "normals": ("nx", "ny", "nz")}
    props = []
    offset = 0
    for field in vertex.dtype.names:
        dtype, field_offset = vertex.dtype.fields[field][:2]
        if field_offset != offset:
            raise ValueError(f"{path}: record field {field!r} is not packed")
        base, shape = (dtype.subdtype if dtype.subdtype else (dtype, ()))
        if base not in _PLY_TYPES:
            raise ValueError(f"{path}: record field {field!r} has no PLY type ({base})")
        labels = names[field] if shape == (3,) else (field,)
        if len(labels) != int(np.prod(shape, dtype=np.int64)):
            raise ValueError(f"{path}: record field {field!r} of shape {shape} has no PLY names")
        props += [(label, base) for label in labels]
        offset += dtype.itemsize
    return props


def _header(vertex: np.ndarray, n: int, path: str, *, pad_to: int = 0) -> bytes:
    """The binary PLY header for ``n`` records like ``vertex``; with ``pad_to``, a padding comment makes
    it exactly ``pad_to`` bytes long (so that a streamed file's header can be rewritten in place)."""
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property {_PLY_TYPES[dtype]} {name}" for name, dtype in _properties(vertex, path)]
    lines.append("end_header")
    text = "\n".join(lines) + "\n"
    if pad_to:
        comment = "comment mocha-mvs "
        fill = pad_to - len(text) - len(comment) - 1
        if fill < 0:
            raise ValueError(f"{path}: a PLY header of {len(text)} bytes does not fit {pad_to}")
        text = text.replace("\nelement", "\n" + comment + " " * fill + "\nelement", 1)
    return text.encode("ascii")


def write_points(path: str | os.PathLike, vertex: np.ndarray) -> None:
    """Write packed vertex records (:func:`point_buffer`, or :func:`write_ply`'s) as binary PLY, atomically.

    Fields ``xyz``, ``rgb`` and ``normals`` (3 values each) become ``x y z``, ``red green blue`` and
    ``nx ny nz``; a scalar field keeps its name. The records are written as they are, in one call.
    """
    path = os.fspath(path)
    if vertex.ndim != 1 or vertex.dtype.names is None:
        raise ValueError(f"{path}: expected a 1-D structured array of vertex records")
    data = np.ascontiguousarray(vertex)  # a slice [:n] of a buffer is contiguous already: no copy
    with atomic_open(path, "wb") as f:
        f.write(_header(vertex, len(vertex), path))
        f.write(memoryview(data.view(np.uint8)))


# fdatasync is POSIX but missing on macOS and Windows, where fsync does the same job here.
_datasync = getattr(os, "fdatasync", os.fsync)


class PointStream:
    """A binary PLY written while its records are still being made, atomically.

    :meth:`write` hands a block of records to a writer thread and returns at once; the block must not
    change until the returned future is done. The header reserves room for any vertex count (a
    padding comment) and is rewritten with the real count when the ``with`` block ends, which then
    syncs the file to disk and renames it into place. The writer syncs every ``sync_bytes`` too, so
    that the disk writes while the caller computes instead of all at the end. An exception inside the
    block, or a failed write, removes the partial file: nothing appears under ``path``.
    """

    _COUNT_DIGITS = 20  # the header is sized for a count of this many digits

    def __init__(self, path: str | os.PathLike, records: np.dtype, *, sync_bytes: int = 64 << 20):
        self.path = os.fspath(path)
        self._example = np.empty(0, dtype=records)
        # + 32: room for the padding comment's own words.
        self._header_bytes = len(_header(self._example, 10**self._COUNT_DIGITS - 1, self.path)) + 32
        self._sync_bytes = sync_bytes
        self._count = 0
        self._unsynced = 0
        self._context = atomic_open(self.path, "wb")
        self._file = None
        self._executor = None
        self._futures = []

    def __enter__(self) -> PointStream:
        import concurrent.futures

        self._file = self._context.__enter__()
        self._file.write(_header(self._example, 0, self.path, pad_to=self._header_bytes))
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ply-write")
        return self

    def write(self, records: np.ndarray):
        """Append ``records`` (1-D, this stream's dtype) in the writer thread; returns its future."""
        if records.dtype != self._example.dtype or records.ndim != 1:
            raise ValueError(f"{self.path}: expected 1-D records of {self._example.dtype}, got {records.dtype}")
        self._count += len(records)
        future = self._executor.submit(self._append, records)
        self._futures.append(future)
        return future

    def _append(self, records: np.ndarray) -> None:
        self._file.write(memoryview(np.ascontiguousarray(records).view(np.uint8)))
        self._unsynced += records.nbytes
        if self._unsynced >= self._sync_bytes:
            self._file.flush()
            _datasync(self._file.fileno())
            self._unsynced = 0

    def __len__(self) -> int:
        return self._count

    def __exit__(self, kind, value, traceback) -> bool:
        self._executor.shutdown(wait=True)
        if kind is None:
            try:
                for future in self._futures:
                    future.result()  # a failed write (disk full) raises here
                self._file.seek(0)
                self._file.write(_header(self._example, self._count, self.path, pad_to=self._header_bytes))
                self._file.seek(0, os.SEEK_END)
            except BaseException as error:
                self._context.__exit__(type(error), error, error.__traceback__)  # removes the partial file
                raise
        # atomic_open's exit: flush, fsync and rename, or remove the partial file.
        self._context.__exit__(kind, value, traceback)
        return False


def write_ply(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray | None = None,
              normals: np.ndarray | None = None, confidence: np.ndarray | None = None) -> None:
    """Write a binary little-endian point-cloud PLY atomically.

    Args:
        path: output file.
        xyz: N x 3 positions (stored as float32).
        rgb: N x 3 colours; float input is taken as [0, 1], integer input as [0, 255].
        normals: N x 3 normals (float32).
        confidence: N per-point confidence (float32).
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise MochaInputError(f"{os.fspath(path)}: xyz must be N x 3, got shape {xyz.shape}")
    n = xyz.shape[0]
    fields = [("xyz", "<f4", (3,))]
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise MochaInputError(f"{os.fspath(path)}: normals must be {n} x 3, got {normals.shape}")
        fields.append(("normals", "<f4", (3,)))
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise MochaInputError(f"{os.fspath(path)}: rgb must be {n} x 3, got {rgb.shape}")
        if np.issubdtype(rgb.dtype, np.floating):
            rgb = np.round(np.clip(rgb, 0.0, 1.0) * 255.0)
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
        fields.append(("rgb", "u1", (3,)))
    if confidence is not None:
        confidence = np.asarray(confidence).reshape(-1)
        if confidence.shape != (n,):
            raise MochaInputError(f"{os.fspath(path)}: confidence must have {n} values, got {confidence.shape}")
        fields.append(("confidence", "<f4"))
    vertex = np.empty(n, dtype=fields)
    vertex["xyz"] = xyz
    if normals is not None:
        vertex["normals"] = normals
    if rgb is not None:
        vertex["rgb"] = rgb
    if confidence is not None:
        vertex["confidence"] = confidence
    write_points(path, vertex)
