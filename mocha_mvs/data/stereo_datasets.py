"""Stereo training/validation data: readers with the official validity masks, and the MoCha-Stereo
(RAFT-Stereo/IGEV) augmentations of ``../shared/specs/mocha_stereo_official.md`` §6.3.

Items (a dict of tensors, so the default collate stacks them)::

    left, right   3 x H x W float32 in [0, 255] (what MoCha-Stereo takes)
    disp          1 x H x W float32, left-referenced positive disparity (px), 0 where invalid
    valid         1 x H x W bool

Layouts and validity:

* ``synthetic``: ``mocha synth --stereo``: ``stereo/scan{N}/{vid:08d}/im0.png im1.png disp0GT.pfm``;
  valid where the disparity is finite and > 0.
* ``sceneflow``: FlyingThings3D (``TRAIN``/``TEST``), Monkaa, Driving, ``frames_finalpass`` (upstream
  trains on finalpass only) with ``disparity/*.pfm``; dense, valid where ``|d| < 512``.
* ``kitti2015`` (``training/image_2``, ``image_3``, ``disp_occ_0``) and ``kitti2012``
  (``training/colored_0``, ``colored_1``, ``disp_occ``): 16-bit PNG, ``d = value / 256``, valid where
  value > 0.
* ``middlebury`` (MiddEval3 ``training{F,H,Q}/{scene}/im0.png im1.png disp0GT.pfm mask0nocc.png``):
  valid where finite and the non-occluded mask is 255.
* ``middlebury_v2`` (2001/2003 pairs: tsukuba ``im3/im4/disp3.pgm`` / 16, venus ``im2/im6/disp2.pgm`` / 8,
  teddy/cones ``disp2.png`` / 4): valid where the value is > 0.

Augmentation is deterministic per (seed, epoch, index), as the DTU datasets: a resumed run sees the
same crops.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.images import read_image
from mocha_mvs.io.pfm import read_pfm

__all__ = ["AugmentConfig", "StereoAugmentor", "StereoDataset", "read_kitti_disparity", "stereo_samples",
           "STEREO_KINDS"]

STEREO_KINDS = ("synthetic", "sceneflow", "kitti2015", "kitti2012", "middlebury", "middlebury_v2")
SCENEFLOW_MAX_DISP = 512.0  # upstream's validity bound for the dense SceneFlow maps

# (left, right, disparity file, divisor) of the Middlebury v2 pairs.
_MIDDLEBURY_V2 = {"tsukuba": ("im3.png", "im4.png", "disp3.pgm", 16.0),
                  "venus": ("im2.png", "im6.png", "disp2.pgm", 8.0),
                  "teddy": ("im2.png", "im6.png", "disp2.png", 4.0), "cones": ("im2.png", "im6.png", "disp2.png", 4.0)}


def read_kitti_disparity(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """KITTI 16-bit disparity PNG -> ``(disp H x W float32 px, valid H x W bool)`` (0 = no GT)."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise MochaInputError(f"{p}: disparity file not found")
    raw = cv2.imread(p, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        raise MochaFormatError(p, "expected a single-channel 16-bit PNG (KITTI disparity = value / 256)")
    return raw.astype(np.float32) / 256.0, raw > 0


def _read_8bit_disparity(path: str, divisor: float) -> tuple[np.ndarray, np.ndarray]:
    if not os.path.isfile(path):
        raise MochaInputError(f"{path}: disparity file not found")
    raw = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if raw is None:
        raise MochaFormatError(path, "not a readable 8-bit disparity image")
    return raw.astype(np.float32) / divisor, raw > 0


def _read_pfm_disparity(path: str, max_abs: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    disp = read_pfm(path)
    if disp.ndim == 3:  # SceneFlow stores some maps with 3 identical channels
        disp = disp[..., 0]
    valid = np.isfinite(disp) & (disp > 0)
    if max_abs is not None:
        valid &= np.abs(np.where(np.isfinite(disp), disp, 0.0)) < max_abs
    return np.where(valid, disp, 0.0).astype(np.float32), valid


def _require(paths: list, what: str, root: str) -> list:
    if not paths:
        raise MochaInputError(f"{root}: no {what} found")
    return paths


def stereo_samples(kind: str, root: str | os.PathLike, split: str = "training", scenes=None) -> list[tuple]:
    """List ``(left, right, disparity, reader)`` samples of a dataset root; raises if none or one is incomplete.

    Args:
        kind: one of :data:`STEREO_KINDS`.
        root: the dataset root.
        split: SceneFlow ``TRAIN``/``TEST`` (FlyingThings3D; Monkaa and Driving are added to ``TRAIN``),
            Middlebury ``F``/``H``/``Q`` resolution; ignored otherwise.
        scenes: optional subset: synthetic scan numbers, KITTI frame ids, Middlebury scene names.
    """
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise MochaInputError(f"{root}: stereo dataset root not found")
    out: list[tuple] = []
    if kind == "synthetic":
        dirs = sorted(glob.glob(os.path.join(root, "stereo", "scan*", "*")))
        if scenes is not None:
            wanted = {f"scan{int(s)}" for s in scenes}
            present = {os.path.basename(os.path.dirname(d)) for d in dirs}
            absent = sorted(wanted - present)
            if absent:
                raise MochaInputError(f"{root}/stereo: {absent[0]} is in the scan list but not in the dataset")
            dirs = [d for d in dirs if os.path.basename(os.path.dirname(d)) in wanted]
        for d in _require(dirs, "stereo/scan*/<view>/ folders", root):
            out.append((os.path.join(d, "im0.png"), os.path.join(d, "im1.png"), os.path.join(d, "disp0GT.pfm"), "pfm"))
    elif kind == "sceneflow":
        patterns = [("FlyingThings3D", f"{split}/*/*/left/*.png")]
        if split == "TRAIN":
            patterns += [("Monkaa", "*/left/*.png"), ("Driving", "*/*/*/left/*.png")]
        for sub, pat in patterns:
            lefts = sorted(glob.glob(os.path.join(root, sub, "frames_finalpass", pat)))
            for left in lefts:
                rel = os.path.relpath(left, os.path.join(root, sub, "frames_finalpass"))
                disp = os.path.join(root, sub, "disparity", os.path.splitext(rel)[0] + ".pfm")
                out.append((left, left.replace(f"{os.sep}left{os.sep}", f"{os.sep}right{os.sep}"), disp, "sceneflow"))
        _require(out, "frames_finalpass/**/left/*.png images", root)
    elif kind in ("kitti2015", "kitti2012"):
        left_dir, right_dir, disp_dir = (("image_2", "image_3", "disp_occ_0") if kind == "kitti2015"
                                         else ("colored_0", "colored_1", "disp_occ"))
        lefts = _require(sorted(glob.glob(os.path.join(root, "training", left_dir, "*_10.png"))),
                         f"training/{left_dir}/*_10.png images", root)
        if scenes is not None:  # frame ids, e.g. "000042", to hold some out for validation
            lefts = [p for p in lefts if os.path.basename(p)[:6] in {str(s).zfill(6) for s in scenes}]
        for left in lefts:
            name = os.path.basename(left)
            out.append((left, os.path.join(root, "training", right_dir, name),
                        os.path.join(root, "training", disp_dir, name), "kitti"))
    elif kind == "middlebury":
        res = split if split in ("F", "H", "Q") else "F"
        dirs = sorted(glob.glob(os.path.join(root, f"training{res}", "*")))
        if scenes is not None:
            dirs = [d for d in dirs if os.path.basename(d) in set(scenes)]
        for d in _require(dirs, f"training{res}/<scene>/ folders", root):
            out.append((os.path.join(d, "im0.png"), os.path.join(d, "im1.png"), os.path.join(d, "disp0GT.pfm"),
                        "middlebury"))
    elif kind == "middlebury_v2":
        names = sorted(n for n in _MIDDLEBURY_V2 if os.path.isdir(os.path.join(root, n)))
        if scenes is not None:
            names = [n for n in names if n in set(scenes)]
        for n in _require(names, "Middlebury v2 scenes (tsukuba, venus, teddy, cones)", root):
            left, right, disp, div = _MIDDLEBURY_V2[n]
            out.append((os.path.join(root, n, left), os.path.join(root, n, right), os.path.join(root, n, disp),
                        f"8bit/{div}"))
    else:
        raise MochaInputError(f"unknown stereo dataset kind {kind!r}; expected one of {', '.join(STEREO_KINDS)}")
    for sample in out:
        for p in sample[:3]:
            if not os.path.isfile(p):
                raise MochaInputError(f"{p} does not exist (sample of {kind} dataset {root})")
    return out


def _read_disparity(path: str, reader: str) -> tuple[np.ndarray, np.ndarray]:
    if reader == "pfm":
        return _read_pfm_disparity(path)
    if reader == "sceneflow":
        return _read_pfm_disparity(path, SCENEFLOW_MAX_DISP)
    if reader == "kitti":
        return read_kitti_disparity(path)
    if reader == "middlebury":
        disp, valid = _read_pfm_disparity(path)
        mask_path = os.path.join(os.path.dirname(path), "mask0nocc.png")
        if os.path.isfile(mask_path):
            nocc = cv2.imread(mask_path, cv2.IMREAD_GRAYSCALE)
            if nocc is None or nocc.shape != disp.shape:
                raise MochaFormatError(mask_path, f"expected an 8-bit mask of {disp.shape[1]}x{disp.shape[0]}")
            valid &= nocc == 255
        return np.where(valid, disp, 0.0).astype(np.float32), valid
    if reader.startswith("8bit/"):
        return _read_8bit_disparity(path, float(reader.split("/")[1]))
    raise ValueError(reader)


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation of §6.3. ``sparse`` selects the SparseFlowAugmentor rules (KITTI, Middlebury).

    Defaults are the dense (SceneFlow) settings; :meth:`sparse_defaults` gives the sparse ones.
    """

    crop: tuple[int, int] = (320, 736)  # H, W
    min_scale: float = -0.2  # log2 of the spatial scale range
    max_scale: float = 0.4
    stretch_prob: float = 0.8  # dense only: an extra per-axis stretch 2^U(-0.2, 0.2)
    max_stretch: float = 0.2
    spatial_prob: float = 1.0  # sparse: 0.8
    brightness: float = 0.4  # sparse: 0.3
    contrast: float = 0.4
    saturation: tuple[float, float] = (0.0, 1.4)
    hue: float = 0.5 / np.pi  # sparse: 0.3 / pi
    asymmetric_prob: float = 0.2
    eraser_prob: float = 0.5
    eraser_size: tuple[int, int] = (50, 100)  # box side range (px) of the right-image eraser
    yjitter: bool = True  # dense only
    sparse: bool = False

    @staticmethod
    def sparse_defaults(crop: tuple[int, int] = (320, 736)) -> AugmentConfig:
        return AugmentConfig(crop=crop, spatial_prob=0.8, brightness=0.3, contrast=0.3, hue=0.3 / np.pi,
                             stretch_prob=0.0, yjitter=False, sparse=True)


def _color_jitter(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """torchvision ColorJitter on ``H x W x 3`` float in [0, 255]: the four ops in random order."""
    b = rng.uniform(max(0.0, 1 - cfg.brightness), 1 + cfg.brightness)
    c = rng.uniform(max(0.0, 1 - cfg.contrast), 1 + cfg.contrast)
    s = rng.uniform(*cfg.saturation)
    h = rng.uniform(-cfg.hue, cfg.hue)
    out = img.astype(np.float32) / 255.0
    for op in rng.permutation(4):
        grey = out @ np.array([0.299, 0.587, 0.114], dtype=np.float32)  # H x W
        if op == 0:
            out = out * b
        elif op == 1:
            out = c * out + (1 - c) * float(grey.mean())
        elif op == 2:
            out = s * out + (1 - s) * grey[..., None]
        else:
            hsv = cv2.cvtColor(np.clip(out, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)  # H in degrees
            hsv[..., 0] = (hsv[..., 0] + h * 360.0) % 360.0
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        out = np.clip(out, 0.0, 1.0)
    return (out * 255.0).astype(np.float32)


def _resize_sparse(disp: np.ndarray, valid: np.ndarray, fx: float, fy: float) -> tuple[np.ndarray, np.ndarray]:
    """Move each valid GT pixel to its rounded new position (RAFT ``resize_sparse_flow_map``): no
    interpolation across the holes of sparse GT."""
    h, w = disp.shape
    ys, xs = np.nonzero(valid)
    h1, w1 = int(round(h * fy)), int(round(w * fx))
    x1 = np.round(xs * fx).astype(np.int64)
    y1 = np.round(ys * fy).astype(np.int64)
    keep = (x1 >= 0) & (x1 < w1) & (y1 >= 0) & (y1 < h1)
    out = np.zeros((h1, w1), np.float32)
    ok = np.zeros((h1, w1), bool)
    out[y1[keep], x1[keep]] = disp[ys[keep], xs[keep]] * fx
    ok[y1[keep], x1[keep]] = True
    return out, ok


class StereoAugmentor:
    """Photometric (jitter, right-image eraser) and spatial (scale, stretch, crop, y-jitter) augmentation.

    ``__call__(left, right, disp, valid, rng)`` on ``H x W x 3`` float [0, 255] images and ``H x W``
    disparity/validity; returns the same at the crop size.
    """

    def __init__(self, cfg: AugmentConfig):
        self.cfg = cfg

    def __call__(self, left, right, disp, valid, rng: np.random.Generator):
        cfg = self.cfg
        if rng.random() < cfg.asymmetric_prob:
            left, right = _color_jitter(left, rng, cfg), _color_jitter(right, rng, cfg)
        else:
            both = _color_jitter(np.concatenate([left, right], axis=0), rng, cfg)
            left, right = both[: left.shape[0]], both[left.shape[0]:]
        if rng.random() < cfg.eraser_prob:
            right = right.copy()
            mean = right.reshape(-1, 3).mean(0)
            h, w = right.shape[:2]
            for _ in range(int(rng.integers(1, 3))):
                x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
                dx, dy = (int(rng.integers(*cfg.eraser_size)) for _ in range(2))
                right[y0:y0 + dy, x0:x0 + dx] = mean
        ch, cw = cfg.crop
        h, w = left.shape[:2]
        margin = 8
        floor = max((ch + margin) / h, (cw + margin) / w)  # the scaled image must still hold the crop
        scale = 2 ** rng.uniform(cfg.min_scale, cfg.max_scale)
        sx = sy = scale
        if rng.random() < cfg.stretch_prob:
            sx *= 2 ** rng.uniform(-cfg.max_stretch, cfg.max_stretch)
            sy *= 2 ** rng.uniform(-cfg.max_stretch, cfg.max_stretch)
        sx, sy = max(sx, floor), max(sy, floor)
        if rng.random() < cfg.spatial_prob or floor > 1:
            left = cv2.resize(left, None, fx=sx, fy=sy, interpolation=cv2.INTER_LINEAR)
            right = cv2.resize(right, None, fx=sx, fy=sy, interpolation=cv2.INTER_LINEAR)
            if cfg.sparse:
                disp, valid = _resize_sparse(disp, valid, sx, sy)
            else:
                disp = cv2.resize(disp, None, fx=sx, fy=sy, interpolation=cv2.INTER_LINEAR) * sx
                valid = cv2.resize(valid.astype(np.uint8), None, fx=sx, fy=sy, interpolation=cv2.INTER_NEAREST) > 0
                disp, valid = disp[: left.shape[0], : left.shape[1]], valid[: left.shape[0], : left.shape[1]]
        h, w = left.shape[:2]
        if cfg.sparse:
            y0 = int(np.clip(rng.integers(0, h - ch + 20 + 1), 0, h - ch))
            x0 = int(np.clip(rng.integers(-50, w - cw + 50 + 1), 0, w - cw))
            y1 = y0
        elif cfg.yjitter and h - ch - 2 > 2:
            y0 = int(rng.integers(2, h - ch - 2))
            x0 = int(rng.integers(2, w - cw - 2)) if w - cw - 2 > 2 else 0
            y1 = y0 + int(rng.integers(-2, 3))
        else:
            y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
            y1 = y0
        return (left[y0:y0 + ch, x0:x0 + cw], right[y1:y1 + ch, x0:x0 + cw], disp[y0:y0 + ch, x0:x0 + cw],
                valid[y0:y0 + ch, x0:x0 + cw])


class StereoDataset(torch.utils.data.Dataset):
    """One stereo dataset of :data:`STEREO_KINDS`, optionally augmented, deterministic per (seed, epoch, index).

    Args:
        kind, root, split, scenes: see :func:`stereo_samples`.
        augment: an :class:`AugmentConfig` (training) or None (validation: full images).
        seed: base seed of the per-item generator.
    """

    def __init__(self, kind: str, root: str | os.PathLike, split: str = "training", scenes=None,
                 augment: AugmentConfig | None = None, seed: int = 0):
        self.kind = kind
        self.samples = stereo_samples(kind, root, split, scenes)
        self.augmentor = StereoAugmentor(augment) if augment is not None else None
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        left_p, right_p, disp_p, reader = self.samples[index]
        left = read_image(left_p).astype(np.float32)
        right = read_image(right_p).astype(np.float32)
        disp, valid = _read_disparity(disp_p, reader)
        if left.shape != right.shape or disp.shape != left.shape[:2]:
            raise MochaInputError(f"{left_p}: left {left.shape[1]}x{left.shape[0]}, right {right.shape[1]}x"
                                  f"{right.shape[0]} and disparity {disp.shape[1]}x{disp.shape[0]} differ in size")
        if self.augmentor is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            left, right, disp, valid = self.augmentor(left, right, disp, valid, rng)
        disp = np.where(valid, disp, 0.0).astype(np.float32)
        return {
            "left": torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1))),
            "right": torch.from_numpy(np.ascontiguousarray(right.transpose(2, 0, 1))),
            "disp": torch.from_numpy(np.ascontiguousarray(disp))[None],
            "valid": torch.from_numpy(np.ascontiguousarray(valid))[None],
        }
