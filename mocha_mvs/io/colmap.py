"""COLMAP sparse models (``cameras``, ``images``, ``points3D``; text ``.txt`` or binary ``.bin``).

Written from COLMAP's documented output format (colmap.github.io/format.html), without COLMAP or
pycolmap. What the files hold, in the names of this project:

* ``cameras``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; the parameter count is fixed by the model
  (:data:`CAMERA_MODELS`, whose ids the binary file stores).
* ``images``: per registered image ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then a line of
  ``X Y POINT3D_ID`` triples (``-1``: no 3-D point). ``(q, t)`` is world-to-camera, so it is
  ``cam_T_world`` directly (:attr:`ColmapImage.cam_T_world`).
* ``points3D``: ``POINT3D_ID X Y Z R G B ERROR`` then the track, ``IMAGE_ID POINT2D_IDX`` pairs.

COLMAP puts the image origin at the *corner* of the top-left pixel (its centre is at (0.5, 0.5)),
this project at its *centre* (docs/CONVENTIONS.md). Keypoints and principal points are kept as
COLMAP stores them here; :meth:`ColmapCamera.pinhole_K` and its inverse
:func:`pinhole_camera` convert (``cx_ours = cx_colmap - 0.5``).

Binary files are little endian: a ``uint64`` count, then per camera ``uint32 id, int32 model id,
uint64 width, uint64 height, float64 params``; per image ``uint32 id, 4 float64 q, 3 float64 t,
uint32 camera id, NUL-terminated name, uint64 count, (float64 x, float64 y, uint64 point id)``
(``2^64 - 1``: none); per point ``uint64 id, 3 float64, 3 uint8, float64 error, uint64 track length,
(uint32 image id, uint32 point2D index)``. COLMAP >= 3.12 also writes ``rigs`` and ``frames``; the
three files above are complete for single-camera frames, so the other two are not read.

Every malformed file raises :class:`~mocha_mvs.errors.MochaFormatError` naming the file (and the
line, for text) and what was expected.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.atomic import atomic_open

__all__ = ["CAMERA_MODELS", "ColmapCamera", "ColmapImage", "ColmapPoints", "ColmapModel", "read_colmap_model",
           "write_colmap_model", "find_model_files", "pinhole_camera", "rotation_from_quaternion",
           "quaternion_from_rotation"]

# Model name -> (binary id, parameter names), COLMAP's camera model list.
CAMERA_MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "FOV": (7, ("fx", "fy", "cx", "cy", "omega")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1",
                                        "s0", "s1", "s2", "s3")),
    "SIMPLE_DIVISION": (12, ("f", "cx", "cy", "k")),
    "DIVISION": (13, ("fx", "fy", "cx", "cy", "k")),
    "SIMPLE_FISHEYE": (14, ("f", "cx", "cy")),
    "FISHEYE": (15, ("fx", "fy", "cx", "cy")),
    "EUCM": (16, ("fx", "fy", "cx", "cy", "alpha", "beta")),
    "EQUIRECTANGULAR": (17, ("w", "h")),
}
_MODEL_BY_ID = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}
_FILES = ("cameras", "images", "points3D")


@dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera: its model, the image size it belongs to and its parameters (COLMAP pixels)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def param(self, name: str) -> float:
        """The parameter called ``name`` in COLMAP's list for this model (``f`` stands for ``fx`` and ``fy``)."""
        names = CAMERA_MODELS[self.model][1]
        if name in ("fx", "fy") and "f" in names:
            name = "f"
        return float(self.params[names.index(name)])

    def pinhole_K(self) -> np.ndarray:
        """3 x 3 K of the pinhole part (focal lengths, principal point) in this project's pixel-centre
        convention; the distortion parameters are not in it."""
        names = CAMERA_MODELS[self.model][1]
        if not {"cx", "cy"} <= set(names):
            raise MochaInputError(f"camera {self.camera_id}: model {self.model} has no pinhole part")
        return np.array([[self.param("fx"), 0.0, self.param("cx") - 0.5],
                         [0.0, self.param("fy"), self.param("cy") - 0.5],
                         [0.0, 0.0, 1.0]])


def pinhole_camera(camera_id: int, K: np.ndarray, width: int, height: int) -> ColmapCamera:
    """A COLMAP ``PINHOLE`` camera for a 3 x 3 K in this project's pixel-centre convention."""
    K = np.asarray(K, dtype=np.float64)
    if abs(K[0, 1]) > 1e-9:
        raise MochaInputError(f"camera {camera_id}: COLMAP's PINHOLE model has no skew, K[0,1] = {K[0, 1]}")
    return ColmapCamera(camera_id, "PINHOLE", int(width), int(height),
                        np.array([K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]))


@dataclass
class ColmapImage:
    """One registered image.

    Attributes:
        qvec: (qw, qx, qy, qz), the unit quaternion of the world-to-camera rotation.
        tvec: 3 world-to-camera translation.
        xys: P x 2 float64 keypoints in COLMAP pixels (corner origin).
        point3d_ids: P int64, the 3-D point of each keypoint or -1.
    """

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def cam_T_world(self) -> np.ndarray:
        """4 x 4 world-to-camera transform."""
        T = np.eye(4)
        T[:3, :3] = rotation_from_quaternion(self.qvec)
        T[:3, 3] = self.tvec
        return T


@dataclass
class ColmapPoints:
    """The 3-D points, column-wise (a Python object per point is too slow for large models).

    Attributes:
        ids: N int64 point ids.
        xyz: N x 3 float64 world positions; rgb: N x 3 uint8; error: N float64 reprojection errors.
        track_image_ids, track_point2d_idx: M int64, the observations of all tracks, concatenated.
        track_offsets: N + 1 int64; point n's observations are ``[track_offsets[n], track_offsets[n+1])``.
    """

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_image_ids: np.ndarray
    track_point2d_idx: np.ndarray
    track_offsets: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def track_point_index(self) -> np.ndarray:
        """M int64: for each observation, the row of its point in ``ids`` / ``xyz``."""
        return np.repeat(np.arange(len(self), dtype=np.int64), np.diff(self.track_offsets))

    @staticmethod
    def from_tracks(ids, xyz, tracks: list[list[tuple[int, int]]], rgb=None, error=None) -> ColmapPoints:
        """Points from per-point lists of ``(image_id, point2d_idx)``."""
        n = len(tracks)
        flat = np.array([obs for track in tracks for obs in track], dtype=np.int64).reshape(-1, 2)
        return ColmapPoints(
            ids=np.asarray(ids, dtype=np.int64), xyz=np.asarray(xyz, dtype=np.float64).reshape(n, 3),
            rgb=np.zeros((n, 3), np.uint8) if rgb is None else np.asarray(rgb, dtype=np.uint8),
            error=np.zeros(n) if error is None else np.asarray(error, dtype=np.float64),
            track_image_ids=flat[:, 0], track_point2d_idx=flat[:, 1],
            track_offsets=np.concatenate([[0], np.cumsum([len(t) for t in tracks])]).astype(np.int64))


@dataclass
class ColmapModel:
    """A sparse model as read: cameras and images by id, the points, and where they came from."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints
    paths: dict[str, str] = field(default_factory=dict)  # "cameras" / "images" / "points3D" -> file


# ---------------------------------------------------------------------------------------------- rotations
def rotation_from_quaternion(q) -> np.ndarray:
    """3 x 3 rotation of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_from_rotation(R) -> np.ndarray:
    """The unit quaternion (w, x, y, z), w >= 0, of the rotation nearest to the 3 x 3 ``R``.

    Camera files carry rotations to 6 decimals, so ``R`` is first projected onto SO(3) (SVD); the
    quaternion then reproduces that projection to float64 precision.
    """
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    # Take the largest of the four squared components to divide by (no cancellation near 180 degrees).
    tr = np.trace(R)
    candidates = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ---------------------------------------------------------------------------------------------- finding files
def find_model_files(folder: str | os.PathLike) -> tuple[dict[str, str], bool]:
    """The three files of the model in ``folder`` and whether they are binary.

    Binary wins where both are complete (COLMAP writes binary by default). A folder holding only
    numbered sub-models (``0/``, ``1/``, as the mapper writes) gets a hint to pick one.
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise MochaInputError(f"{folder}: COLMAP model folder not found")
    for ext, binary in ((".bin", True), (".txt", False)):
        paths = {name: os.path.join(folder, name + ext) for name in _FILES}
        if all(os.path.isfile(p) for p in paths.values()):
            return paths, binary
    found = sorted(n for n in os.listdir(folder) if n.split(".")[0] in _FILES)
    subs = sorted(n for n in os.listdir(folder) if n.isdigit() and os.path.isdir(os.path.join(folder, n)))
    hint = f" (it holds sub-models {', '.join(subs)}/: pass one of them, e.g. {os.path.join(folder, subs[0])})" \
        if subs and not found else ""
    have = f"; found only {', '.join(found)}" if found else ""
    raise MochaInputError(f"{folder}: expected a COLMAP model, cameras, images and points3D as .bin or .txt{have}"
                          f"{hint}")


def read_colmap_model(folder: str | os.PathLike) -> ColmapModel:
    """Read the COLMAP model in ``folder`` (binary if complete, else text).

    Raises:
        MochaInputError: the folder or one of the three files is missing.
        MochaFormatError: a malformed file (truncated, unknown camera model, wrong parameter count,
            a track naming an image that is not in the model, ...).
    """
    paths, binary = find_model_files(folder)
    if binary:
        cameras = _read_cameras_bin(paths["cameras"])
        images = _read_images_bin(paths["images"])
        points = _read_points_bin(paths["points3D"])
    else:
        cameras = _read_cameras_txt(paths["cameras"])
        images = _read_images_txt(paths["images"])
        points = _read_points_txt(paths["points3D"])
    for image in images.values():
        if image.camera_id not in cameras:
            raise MochaFormatError(paths["images"], f"image {image.image_id} ({image.name}) uses camera "
                                   f"{image.camera_id}, which is not in {os.path.basename(paths['cameras'])}")
    unknown = np.setdiff1d(np.unique(points.track_image_ids), np.array(list(images), dtype=np.int64))
    if unknown.size:
        raise MochaFormatError(paths["points3D"], f"tracks observe image ids {unknown[:5].tolist()}, which are not in "
                               f"{os.path.basename(paths['images'])}")
    return ColmapModel(cameras=cameras, images=images, points=points, paths=paths)


# ---------------------------------------------------------------------------------------------- text
def _data_lines(path: str) -> list[tuple[int, str]]:
    """(line number, text) of the lines that are not comments, blank lines included (a blank line is an
    image's empty keypoint list)."""
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except UnicodeDecodeError:
        raise MochaFormatError(path, "not a text file (expected a COLMAP .txt model file)") from None
    return [(i + 1, ln) for i, ln in enumerate(lines) if not ln.lstrip().startswith("#")]


def _numbers(path: str, lineno: int, tokens: list[str], kind, what: str) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise MochaFormatError(path, f"expected {what}, got {' '.join(tokens)!r}", lineno) from None


def _check_params(path: str, where, model: str, params, camera_id: int) -> None:
    if model not in CAMERA_MODELS:
        raise MochaFormatError(path, f"camera {camera_id}: unknown camera model {model!r} "
                               f"(known: {', '.join(CAMERA_MODELS)})", where)
    names = CAMERA_MODELS[model][1]
    if len(params) != len(names):
        raise MochaFormatError(path, f"camera {camera_id}: model {model} has {len(names)} parameters "
                               f"({', '.join(names)}), got {len(params)}", where)
    if not np.all(np.isfinite(params)):
        raise MochaFormatError(path, f"camera {camera_id}: non-finite parameter", where)


def _read_cameras_txt(path: str) -> dict[int, ColmapCamera]:
    cameras = {}
    for lineno, text in _data_lines(path):
        tok = text.split()
        if not tok:
            continue
        if len(tok) < 4:
            raise MochaFormatError(path, f"expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {text.strip()!r}",
                                   lineno)
        cid, w, h = _numbers(path, lineno, [tok[0], tok[2], tok[3]], int, "integer CAMERA_ID, WIDTH and HEIGHT")
        params = np.array(_numbers(path, lineno, tok[4:], float, "numeric camera parameters"))
        _check_params(path, lineno, tok[1], params, cid)
        if cid in cameras:
            raise MochaFormatError(path, f"camera {cid} appears twice", lineno)
        cameras[cid] = ColmapCamera(cid, tok[1], w, h, params)
    return cameras


def _read_images_txt(path: str) -> dict[int, ColmapImage]:
    lines = _data_lines(path)
    images = {}
    k = 0
    while k < len(lines):
        lineno, text = lines[k]
        tok = text.split()
        if not tok:  # blank lines between images
            k += 1
            continue
        if len(tok) < 10:
            raise MochaFormatError(path, "expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got "
                                   f"{text.strip()!r}", lineno)
        iid = _numbers(path, lineno, tok[:1], int, "an integer IMAGE_ID")[0]
        pose = np.array(_numbers(path, lineno, tok[1:8], float, "numeric QW QX QY QZ TX TY TZ"))
        cid = _numbers(path, lineno, tok[8:9], int, "an integer CAMERA_ID")[0]
        if not np.all(np.isfinite(pose)) or np.linalg.norm(pose[:4]) < 1e-12:
            raise MochaFormatError(path, f"image {iid}: the pose must be finite with a non-zero quaternion", lineno)
        # The last image's POINTS2D line may be missing altogether when it has no keypoints (a writer
        # that ends the file without the empty line). COLMAP's reader takes such a file without error
        # (its C++ reader then skips that image, its Python read_write_model.py gives it no points);
        # it is kept here with no points, so that the import's "too few points" warning names it
        # rather than it vanishing.
        p_lineno, p_text = lines[k + 1] if k + 1 < len(lines) else (lineno, "")
        ptok = p_text.split()
        if len(ptok) % 3:
            raise MochaFormatError(path, f"image {iid}: expected X Y POINT3D_ID triples, got {len(ptok)} numbers",
                                   p_lineno)
        vals = np.array(_numbers(path, p_lineno, ptok, float, "numeric X Y POINT3D_ID triples")).reshape(-1, 3)
        if iid in images:
            raise MochaFormatError(path, f"image {iid} appears twice", lineno)
        images[iid] = ColmapImage(iid, pose[:4], pose[4:], cid, " ".join(tok[9:]), xys=vals[:, :2].copy(),
                                  point3d_ids=vals[:, 2].astype(np.int64))
        k += 2
    return images


def _read_points_txt(path: str) -> ColmapPoints:
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    for lineno, text in _data_lines(path):
        tok = text.split()
        if not tok:
            continue
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise MochaFormatError(path, "expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID, POINT2D_IDX) pairs, "
                                   f"got {len(tok)} numbers", lineno)
        pid = _numbers(path, lineno, tok[:1], int, "an integer POINT3D_ID")[0]
        pos = _numbers(path, lineno, tok[1:4], float, "numeric X Y Z")
        col = _numbers(path, lineno, tok[4:7], int, "integer R G B")
        e = _numbers(path, lineno, tok[7:8], float, "a numeric ERROR")[0]
        track = _numbers(path, lineno, tok[8:], int, "integer IMAGE_ID POINT2D_IDX pairs")
        if not np.all(np.isfinite(pos)):
            raise MochaFormatError(path, f"point {pid}: non-finite position", lineno)
        ids.append(pid)
        xyz.append(pos)
        rgb.append(col)
        err.append(e)
        tracks.append(list(zip(track[0::2], track[1::2], strict=True)))
    return ColmapPoints.from_tracks(ids, np.array(xyz, dtype=np.float64).reshape(-1, 3), tracks,
                                    rgb=np.array(rgb, dtype=np.int64).reshape(-1, 3).clip(0, 255), error=err)


# ---------------------------------------------------------------------------------------------- binary
class _Reader:
    """A bounds-checked cursor over a binary file's bytes."""

    def __init__(self, path: str):
        self.path = path
        with open(path, "rb") as f:
            self.data = f.read()
        self.pos = 0

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise MochaFormatError(self.path, f"file ends early at byte {len(self.data)}: expected {what} "
                                   "(truncated or not a COLMAP binary file)")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        if count < 0 or self.pos + size > len(self.data):
            raise MochaFormatError(self.path, f"file ends early at byte {len(self.data)}: expected {what} "
                                   "(truncated or not a COLMAP binary file)")
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise MochaFormatError(self.path, f"file ends early: expected the NUL-terminated {what}")
        raw = self.data[self.pos:end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise MochaFormatError(self.path, f"{what} is not UTF-8 text (not a COLMAP binary file?)") from None

    def count(self, what: str, min_record_bytes: int) -> int:
        (n,) = self.take("<Q", f"the number of {what}")
        # A garbage count would otherwise allocate or loop for ever before failing.
        if n * min_record_bytes > len(self.data) - self.pos:
            raise MochaFormatError(self.path, f"the file says {n} {what}, more than its {len(self.data)} bytes can "
                                   "hold (truncated or not a COLMAP binary file)")
        return n

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise MochaFormatError(self.path, f"{len(self.data) - self.pos} unexpected bytes after the last record "
                                   "(not a COLMAP binary file?)")


def _read_cameras_bin(path: str) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    cameras = {}
    for _ in range(r.count("cameras", 24)):
        cid, mid, w, h = r.take("<IiQQ", "a camera record (id, model id, width, height)")
        if mid not in _MODEL_BY_ID:
            raise MochaFormatError(path, f"camera {cid}: unknown camera model id {mid} (corrupt file, or a COLMAP "
                                   "newer than this reader)")
        model = _MODEL_BY_ID[mid]
        params = r.array(np.dtype("<f8"), len(CAMERA_MODELS[model][1]), f"the parameters of camera {cid}").copy()
        _check_params(path, None, model, params, cid)
        if cid in cameras:
            raise MochaFormatError(path, f"camera {cid} appears twice")
        cameras[cid] = ColmapCamera(cid, model, int(w), int(h), params)
    r.finish()
    return cameras


def _read_images_bin(path: str) -> dict[int, ColmapImage]:
    r = _Reader(path)
    images = {}
    obs = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<u8")])
    for _ in range(r.count("images", 73)):
        iid, *pose, cid = r.take("<I7dI", "an image record (id, quaternion, translation, camera id)")
        name = r.name(f"name of image {iid}")
        (n,) = r.take("<Q", f"the number of keypoints of image {iid}")
        pts = r.array(obs, n, f"the {n} keypoints of image {iid}")
        pose = np.array(pose)
        if not np.all(np.isfinite(pose)) or np.linalg.norm(pose[:4]) < 1e-12:
            raise MochaFormatError(path, f"image {iid} ({name}): the pose must be finite with a non-zero quaternion")
        ids = pts["id"].astype(np.int64)  # 2^64 - 1 wraps to -1, COLMAP's text value for "no point"
        if iid in images:
            raise MochaFormatError(path, f"image {iid} appears twice")
        images[iid] = ColmapImage(iid, pose[:4], pose[4:], cid, name, xys=np.stack([pts["x"], pts["y"]], 1),
                                  point3d_ids=ids)
    r.finish()
    return images


def _read_points_bin(path: str) -> ColmapPoints:
    r = _Reader(path)
    n = r.count("points", 51)
    ids = np.empty(n, np.int64)
    xyz = np.empty((n, 3))
    rgb = np.empty((n, 3), np.uint8)
    err = np.empty(n)
    lengths = np.empty(n, np.int64)
    chunks = []
    head = struct.Struct("<Q3d3BdQ")
    track_dtype = np.dtype([("image", "<u4"), ("idx", "<u4")])
    for k in range(n):
        if r.pos + head.size > len(r.data):
            raise MochaFormatError(path, f"file ends early at byte {len(r.data)}: expected point {k + 1} of {n}")
        pid, x, y, z, cr, cg, cb, e, length = head.unpack_from(r.data, r.pos)
        r.pos += head.size
        chunks.append(r.array(track_dtype, length, f"the track of point {pid}"))
        ids[k], xyz[k], rgb[k], err[k], lengths[k] = pid, (x, y, z), (cr, cg, cb), e, length
    r.finish()
    if not np.all(np.isfinite(xyz)):
        raise MochaFormatError(path, "non-finite point position")
    track = np.concatenate(chunks) if chunks else np.zeros(0, track_dtype)
    return ColmapPoints(ids=ids, xyz=xyz, rgb=rgb, error=err, track_image_ids=track["image"].astype(np.int64),
                        track_point2d_idx=track["idx"].astype(np.int64),
                        track_offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64))


# ---------------------------------------------------------------------------------------------- writing
def write_colmap_model(folder: str | os.PathLike, model: ColmapModel, binary: bool = True) -> dict[str, str]:
    """Write ``cameras``, ``images`` and ``points3D`` into ``folder`` (each file atomically).

    Returns:
        "cameras" / "images" / "points3D" -> the path written.
    """
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    ext = ".bin" if binary else ".txt"
    paths = {name: os.path.join(folder, name + ext) for name in _FILES}
    for name, writer in (("cameras", _cameras_bin if binary else _cameras_txt),
                         ("images", _images_bin if binary else _images_txt),
                         ("points3D", _points_bin if binary else _points_txt)):
        data = writer(getattr(model, "points" if name == "points3D" else name))
        with atomic_open(paths[name], "wb" if binary else "w") as f:
            f.write(data)
    return paths


def _g(v: float) -> str:
    return repr(float(v))  # shortest text that reads back as the same float64


def _cameras_txt(cameras: dict[int, ColmapCamera]) -> str:
    out = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
           f"# Number of cameras: {len(cameras)}"]
    out += [" ".join([str(c.camera_id), c.model, str(c.width), str(c.height), *map(_g, c.params)])
            for c in cameras.values()]
    return "\n".join(out) + "\n"


def _images_txt(images: dict[int, ColmapImage]) -> str:
    out = ["# Image list with two lines of data per image:",
           "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
           f"# Number of images: {len(images)}"]
    for im in images.values():
        out.append(" ".join([str(im.image_id), *map(_g, im.qvec), *map(_g, im.tvec), str(im.camera_id), im.name]))
        out.append(" ".join(f"{_g(x)} {_g(y)} {int(p)}" for (x, y), p in zip(im.xys, im.point3d_ids, strict=True)))
    return "\n".join(out) + "\n"


def _points_txt(points: ColmapPoints) -> str:
    out = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           f"# Number of points: {len(points)}"]
    for n in range(len(points)):
        a, b = points.track_offsets[n], points.track_offsets[n + 1]
        track = " ".join(f"{i} {j}" for i, j in zip(points.track_image_ids[a:b], points.track_point2d_idx[a:b],
                                                    strict=True))
        out.append(" ".join([str(points.ids[n]), *map(_g, points.xyz[n]), *map(str, points.rgb[n]),
                             _g(points.error[n]), track]).rstrip())
    return "\n".join(out) + "\n"


def _cameras_bin(cameras: dict[int, ColmapCamera]) -> bytes:
    parts = [struct.pack("<Q", len(cameras))]
    for c in cameras.values():
        parts.append(struct.pack("<IiQQ", c.camera_id, CAMERA_MODELS[c.model][0], c.width, c.height))
        parts.append(np.asarray(c.params, dtype="<f8").tobytes())
    return b"".join(parts)


def _images_bin(images: dict[int, ColmapImage]) -> bytes:
    parts = [struct.pack("<Q", len(images))]
    obs = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<u8")])
    for im in images.values():
        parts.append(struct.pack("<I7dI", im.image_id, *im.qvec, *im.tvec, im.camera_id))
        parts.append(im.name.encode("utf-8") + b"\0")
        pts = np.empty(len(im.point3d_ids), obs)
        pts["x"], pts["y"] = im.xys[:, 0], im.xys[:, 1]
        pts["id"] = np.asarray(im.point3d_ids, dtype=np.int64).view(np.uint64)  # -1 is 2^64 - 1, COLMAP's "none"
        parts.append(struct.pack("<Q", len(pts)) + pts.tobytes())
    return b"".join(parts)


def _points_bin(points: ColmapPoints) -> bytes:
    parts = [struct.pack("<Q", len(points))]
    head = struct.Struct("<Q3d3BdQ")
    track = np.empty(len(points.track_image_ids), np.dtype([("image", "<u4"), ("idx", "<u4")]))
    track["image"], track["idx"] = points.track_image_ids, points.track_point2d_idx
    for n in range(len(points)):
        a, b = points.track_offsets[n], points.track_offsets[n + 1]
        parts.append(head.pack(int(points.ids[n]), *points.xyz[n], *(int(c) for c in points.rgb[n]),
                               float(points.error[n]), int(b - a)))
        parts.append(track[a:b].tobytes())
    return b"".join(parts)
