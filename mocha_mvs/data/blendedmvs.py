"""BlendedMVS for the trainer (``data.kind: blendedmvs``): the low-resolution release, one item schema.

Layout of the official low-res set (``dataset_low_res``; docs/DATASETS.md)::

    training_list.txt, validation_list.txt           one PID per line (or BlendedMVS_training.txt: LIST_ALIASES)
    {PID}/blended_images/{view:08d}.jpg              768x576 RGB; the {view:08d}_masked.jpg beside them are not read
    {PID}/cams/{view:08d}_cam.txt                    K for 768x576, "DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX"
    {PID}/cams/pair.txt                              up to 10 ranked sources per view
    {PID}/rendered_depth_maps/{view:08d}.pfm         768x576 depth rendered from the scene's mesh, 0 = no surface

Choices, each with its reason:

* **Validity rule.** A GT pixel is valid where its depth is finite, positive and inside the reference
  view's own ``[DEPTH_MIN, DEPTH_MAX]`` (both ends included); every other pixel gets depth 0 and mask
  False. The network's hypotheses span exactly that range and the loss is an L1 on inverse depth
  normalised to it, so a pixel outside has a target no hypothesis can reach and would only pull the
  estimate towards the range's end (wherever a rendered map reaches past its cam file's range). It
  is the rule of IGEV-MVS's BlendedMVS loader
  (gangweiX/IGEV, ``IGEV-MVS/datasets/blendedmvs.py``) and of IterMVS's current one
  (FangjinhuaWang/IterMVS ``datasets/blendedmvs.py`` at dc20a23: both ends inclusive, after the same
  scaling of map and range; its first version, ddb14c4, tested only ``depth > DEPTH_MIN``).
  MVSNet's TensorFlow trainer (``mvsnet/train.py``) instead shrinks the range by one of its 128 plane
  steps at the near end and two at the far end because it classifies into discrete planes. Our
  estimate is continuous (soft-argmin, then iterative updates), so the ends are reachable and
  nothing is shrunk.
* **Depth range.** Per reference view from its own cam file: ``DEPTH_MIN`` and ``DEPTH_MAX``, the
  first and the last number of the depth line (``CamFile.depth_range``), the two numbers IterMVS's
  current reader takes too; ``DEPTH_INTERVAL`` and ``DEPTH_NUM`` are not used (``MIN + INTERVAL x NUM``
  is not taken for the far end), the plane count is the network's (``model.num_depths``). A cam file
  whose depth line is not the 4-value variant is an error naming the file.
* **List files.** The first dataset description (YoYo000/BlendedMVS, commit b9a1c79) put
  ``training_list.txt``, ``validation_list.txt`` and ``all_list.txt`` at the root, each with CRLF line
  ends; the repository's current ``project_lists/`` has ``BlendedMVS_training.txt`` (LF) and
  ``validation_list.txt`` (the only one still in CRLF). The reader accepts either line end, and a
  default list name not found under the root is looked for under its other names
  (:data:`LIST_ALIASES`); the error names every path it tried.
* **Scene scale.** BlendedMVS scenes come in arbitrary units (depth ranges from below 1 to
  hundreds). Each scan is rescaled so that the ``DEPTH_MIN`` of its lowest-numbered usable view
  becomes ``scale_to`` (100, IGEV-MVS's constant; 0 keeps the files' units): translations, depths
  and ranges together, which leaves the geometry unchanged and makes the validation errors (the
  trainer's ``*_mm`` metrics, here in these units) comparable across scans. IGEV-MVS takes the
  ``DEPTH_MIN`` of whichever cam of a scan a loader process happens to read first, so its factor
  depends on the load order; this one does not.
* **Views left out.** The official README warns that a few cam files have ``DEPTH_MIN`` or
  ``DEPTH_MAX`` <= 0 and that pair.txt may list fewer than 10 sources. A view whose depth line is
  4 numbers with ``DEPTH_MIN <= 0``, ``DEPTH_MAX <= DEPTH_MIN`` or ``DEPTH_INTERVAL <= 0`` is left out
  as a reference (no range) and as a source (the project's cam reader refuses the file), as MVSNet
  skips such references; a reference with fewer than ``num_views - 1`` remaining sources is left
  out, as MVSNet, IterMVS and IGEV-MVS do (the DTU reader raises instead: DTU's pair.txt always has
  10). What was left out, and why, is in :attr:`BlendedMVSDataset.skipped`. A rendered map may be
  empty (the README warns of that too): its item has no valid pixel and adds nothing to the loss
  (the losses' masked means count at least one pixel), so it is kept rather than read in full at
  construction to find out.

Items follow ``mocha_mvs.data.schema`` and are deterministic per (seed, epoch, index), with exactly
the DTU reader's draws (``mocha_mvs.data.dtu``): sources drawn without replacement from the first
``top_k`` of pair.txt, then the scene scale U(0.8, 1.25), then each view's colour jitter in view
order, and a training crop's offset last. Construction reads every cam file and the header of every
reference depth map, so a bad file fails before training, not hours in.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from mocha_mvs.data.schema import validate_item
from mocha_mvs.data.transforms import color_jitter, crop_with_K, parse_crop, to_float
from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.cams import CamFile, DepthLine, read_cam
from mocha_mvs.io.images import read_image
from mocha_mvs.io.pairs import read_pair
from mocha_mvs.io.pfm import read_pfm
from mocha_mvs.io.scan import check_image_matches_K

__all__ = ["BlendedMVSLayout", "BlendedMVSDataset", "read_scan_list", "find_scan_list", "LIST_ALIASES"]

# The draw of the training scene scale, as the DTU reader (IGEV-MVS's robust training).
SCALE_RANGE = (0.8, 1.25)

# The other names a default list has had (module docstring, "List files"), tried in this order under the
# data root when the default name is not there. The training list was renamed; the validation list
# moved into project_lists/ under its own name.
LIST_ALIASES = {
    "training_list.txt": ("BlendedMVS_training.txt", "project_lists/BlendedMVS_training.txt"),
    "validation_list.txt": ("project_lists/validation_list.txt",),
}


@dataclass(frozen=True)
class BlendedMVSLayout:
    """Where the files of a BlendedMVS root are (``{pid}`` a project id, ``{view}`` 0-based) and how
    they are read.

    Attributes:
        train_list, val_list: the scan lists, one PID per line; relative paths are looked up under the
            data root first, then from the working directory (e.g. a code's own ``lists/`` folder).
        image_file, cam_file, pair_file, depth_file: path patterns under the root.
        image_size: ``[W, H]`` every image and depth map must have (the low-res set: 768x576), or
            ``[]`` to take it from each scan's first reference image.
        scale_to: each scan is rescaled so that the ``DEPTH_MIN`` of its lowest-numbered usable view
            becomes this (IGEV-MVS: 100); 0 keeps the files' units.
    """

    train_list: str = "training_list.txt"
    val_list: str = "validation_list.txt"
    image_file: str = "{pid}/blended_images/{view:08d}.jpg"
    cam_file: str = "{pid}/cams/{view:08d}_cam.txt"
    pair_file: str = "{pid}/cams/pair.txt"
    depth_file: str = "{pid}/rendered_depth_maps/{view:08d}.pfm"
    image_size: tuple[int, ...] = (768, 576)
    scale_to: float = 100.0


def find_scan_list(root: str | os.PathLike, list_path: str, what: str = "scan list") -> str:
    """The list file: absolute as given; relative under ``root`` first, then from the working directory,
    then (for a name of :data:`LIST_ALIASES`) its other names under ``root``.

    Raises:
        MochaInputError: none exists; the message names the path under ``root`` and ``what``, and the
            other names tried.
    """
    if not list_path:
        raise MochaInputError(f"{what}: no list file given")
    if os.path.isabs(list_path):
        candidates = [list_path]
    else:
        root = os.fspath(root)
        candidates = [os.path.join(root, list_path), list_path]
        candidates += [os.path.join(root, alias) for alias in LIST_ALIASES.get(os.path.normpath(list_path), ())]
    for path in candidates:
        if os.path.isfile(path):
            return path
    also = f" (nor {', '.join(candidates[2:])})" if len(candidates) > 2 else ""
    raise MochaInputError(f"{candidates[0]}: {what} not found{also}")


def read_scan_list(path: str | os.PathLike) -> list[str]:
    """The PIDs of a BlendedMVS list file, in file order (blank lines and CRLF endings allowed).

    Raises:
        MochaInputError: the file does not exist.
        MochaFormatError: a line with more than one token, a PID listed twice, or no PID at all.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise MochaInputError(f"{path}: scan list not found") from None
    except UnicodeDecodeError:
        raise MochaFormatError(path, "not a text file (expected one BlendedMVS PID per line)") from None
    pids: list[str] = []
    for lineno, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) > 1:
            raise MochaFormatError(path, f"expected one PID per line, got {line.strip()!r}", lineno)
        if tokens[0] in pids:
            raise MochaFormatError(path, f"PID {tokens[0]} is listed twice", lineno)
        pids.append(tokens[0])
    if not pids:
        raise MochaFormatError(path, "lists no PID")
    return pids


def _depth_line_unusable(path: str) -> str:
    """Why a cam file's 4-value depth line gives no depth range ('' when it does, or is not such a line).

    Only recognises the quirk the official README documents (DEPTH_MIN or DEPTH_MAX <= 0); every
    other defect is left to :func:`~mocha_mvs.io.cams.read_cam`, which names it.
    """
    try:
        with open(path, encoding="utf-8") as f:
            lines = [ln for ln in f.read().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError):
        return ""
    if len(lines) != 10:
        return ""
    try:
        values = [float(tok) for tok in lines[9].split()]
    except ValueError:
        return ""
    if len(values) != 4 or not all(np.isfinite(values)):
        return ""
    lo, interval, _, hi = values
    if lo <= 0 or hi <= lo or interval <= 0:
        return f"no usable depth range (DEPTH_MIN {lo:g}, DEPTH_INTERVAL {interval:g}, DEPTH_MAX {hi:g})"
    return ""


def _pfm_size(path: str) -> tuple[int, int]:
    """(width, height) from a PFM header; a header that does not parse is read in full, so that
    :func:`~mocha_mvs.io.pfm.read_pfm` names its defect."""
    try:
        with open(path, "rb") as f:
            head = f.read(64).split(b"\n")
    except FileNotFoundError:
        raise MochaInputError(f"{path}: PFM file not found") from None
    try:
        if len(head) >= 3 and head[0].strip() == b"Pf":
            w, h = (int(v) for v in head[1].split())
            return w, h
    except ValueError:
        pass
    depth = read_pfm(path)
    if depth.ndim != 2:
        raise MochaFormatError(path, f"expected a 1-channel depth map (Pf), got {depth.shape[2]} channels")
    return depth.shape[1], depth.shape[0]


class BlendedMVSDataset(torch.utils.data.Dataset):
    """BlendedMVS training/validation samples: every usable (scan, reference view).

    Args:
        root: the data root (``dataset_low_res``).
        scans: PIDs (:func:`read_scan_list` of the official lists).
        num_views: reference + sources (IGEV-MVS: 5).
        robust: training augmentation (IGEV-MVS): sources drawn from the first ``top_k`` of pair.txt,
            scene scale U(0.8, 1.25), colour jitter. Off: the first sources, scale 1, no jitter.
        seed: base seed of the per-item generator.
        layout: file locations and sizes (defaults: the official low-res set).
        top_k: the pool of sources a robust item draws from (pair.txt lists at most 10).
        check_files: verify at construction that every image and depth map an item can read exists and
            that each reference depth map has the image size (its header only).
        crop: (H, W), multiples of 32, or None for full images; as the DTU reader's (a random crop per
            training item, the centre crop without ``robust``).
        scans_from: where ``scans`` come from (the list file, or the config setting that lists them), named
            in the errors about them; None: the errors name the root only.
        layout_from: where ``layout`` comes from (e.g. ``data.blendedmvs of CONFIG``), named in the errors
            about its settings.
    """

    def __init__(self, *, root: str | os.PathLike, scans, num_views: int = 5, robust: bool = True, seed: int = 0,
                 layout: BlendedMVSLayout | None = None, top_k: int = 10, check_files: bool = True,
                 crop: tuple[int, int] | None = None, scans_from: str | None = None, layout_from: str | None = None):
        self.root = os.fspath(root)
        self.layout = layout or BlendedMVSLayout()
        self.num_views = int(num_views)
        self.robust = robust
        self.seed = seed
        self.top_k = top_k
        self.epoch = 0
        self.scans = [str(s) for s in scans]
        self.scans_from = scans_from
        self.layout_from = layout_from
        if self.num_views < 2:
            raise MochaInputError(f"num_views {self.num_views}: need a reference and at least one source")
        if not os.path.isdir(self.root):
            raise MochaInputError(f"{self.root}: BlendedMVS root not found")
        if not self.scans:
            where = f"{self.scans_from} (for {self.root})" if self.scans_from else self.root
            raise MochaInputError(f"{where}: the scan list is empty")
        self.skipped: list[tuple[str, int, str]] = []
        self.cams: dict[tuple[str, int], CamFile] = {}
        self.scan_scale: dict[str, float] = {}
        self.sizes: dict[str, tuple[int, int]] = {}
        self.metas: list[tuple[str, int, list[int]]] = []
        for pid in self.scans:
            self._index_scan(pid, check_files)
        self.crop = self._check_crop(crop)

    # ------------------------------------------------------------------ construction
    def _path(self, pattern: str, pid: str, view: int = 0) -> str:
        return os.path.join(self.root, pattern.format(pid=pid, view=view))

    def _index_scan(self, pid: str, check_files: bool) -> None:
        scan_dir = os.path.join(self.root, pid)
        if not os.path.isdir(scan_dir):
            if self.scans_from:
                raise MochaInputError(f"{self.scans_from}: PID {pid} is listed but {scan_dir} does not exist")
            raise MochaInputError(f"PID {pid} is in the scan list but {scan_dir} does not exist")
        pair_path = self._path(self.layout.pair_file, pid)
        pairs = read_pair(pair_path)
        usable: set[int] = set()
        for view in pairs.refs:
            cam_path = self._path(self.layout.cam_file, pid, view)
            why = _depth_line_unusable(cam_path)
            if why:
                self.skipped.append((pid, view, f"{cam_path}: {why}"))
                continue
            self.cams[(pid, view)] = read_cam(cam_path, expect_depth_line=DepthLine.MIN_INTERVAL_NUM_MAX)
            usable.add(view)
        if not usable:
            raise MochaInputError(f"{scan_dir}: no view of PID {pid} has a usable depth range")
        metas = []
        for ref, srcs in zip(pairs.refs, pairs.sources, strict=True):
            if ref not in usable:
                continue
            kept = [s for s in srcs if s in usable]
            if len(kept) < self.num_views - 1:
                self.skipped.append((pid, ref, f"{pair_path}: view {ref} has {len(kept)} usable sources, "
                                               f"{self.num_views - 1} needed"))
                continue
            metas.append((pid, ref, kept))
        size = self._scan_size(pid, min(usable))
        self.sizes[pid] = size
        w, h = size
        for view in sorted(usable):
            check_image_matches_K(self._path(self.layout.image_file, pid, view),
                                  self._path(self.layout.cam_file, pid, view), self.cams[(pid, view)].K, w, h)
        if check_files:
            self._check_files(pid, metas, size)
        first = self.cams[(pid, min(usable))].depth_min
        self.scan_scale[pid] = self.layout.scale_to / first if self.layout.scale_to > 0 else 1.0
        self.metas += metas

    def _scan_size(self, pid: str, first_view: int) -> tuple[int, int]:
        if len(self.layout.image_size) not in (0, 2):
            where = f"{self.layout_from}: " if self.layout_from else ""
            raise MochaInputError(f"{where}image_size {list(self.layout.image_size)}: expected [W, H] or []")
        if self.layout.image_size:
            w, h = (int(v) for v in self.layout.image_size)
            return w, h
        h, w = read_image(self._path(self.layout.image_file, pid, first_view)).shape[:2]
        return w, h

    def _check_files(self, pid: str, metas: list, size: tuple[int, int]) -> None:
        sources = self.top_k if self.robust else self.num_views - 1
        views = sorted({v for _, ref, srcs in metas for v in [ref, *srcs[:sources]]})
        missing = [p for p in (self._path(self.layout.image_file, pid, v) for v in views) if not os.path.isfile(p)]
        depth_paths = [self._path(self.layout.depth_file, pid, ref) for _, ref, _ in metas]
        missing += [p for p in depth_paths if not os.path.isfile(p)]
        if missing:
            raise MochaInputError(f"{os.path.join(self.root, pid)}: {missing[0]} does not exist ({len(missing)} files "
                                  f"missing that pair.txt needs)")
        for path in depth_paths:
            w, h = _pfm_size(path)
            if (w, h) != size:
                raise MochaFormatError(path, f"the depth map is {w}x{h}, the images are {size[0]}x{size[1]}")

    def _check_crop(self, crop) -> tuple[int, int] | None:
        crop = parse_crop(crop)
        if crop is None:
            return None
        ch, cw = crop
        for pid, (w, h) in self.sizes.items():
            if ch > h or cw > w:
                raise MochaInputError(f"crop (H, W) = ({ch}, {cw}): larger than the {w}x{h} images of PID {pid}")
        return ch, cw

    # ------------------------------------------------------------------ items
    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation stream (call once per epoch; items stay deterministic per epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.metas)

    def __getitem__(self, index: int) -> dict:
        pid, ref, srcs = self.metas[index]
        # The draws and their order are the DTU reader's, so both readers share one determinism rule.
        rng = np.random.default_rng([self.seed, self.epoch, index])
        if self.robust:
            pool = srcs[: self.top_k]
            chosen = rng.choice(len(pool), size=self.num_views - 1, replace=False)
            views = [ref] + [pool[i] for i in chosen]
            scale = float(rng.uniform(*SCALE_RANGE))
        else:
            views = [ref] + srcs[: self.num_views - 1]
            scale = 1.0
        total = self.scan_scale[pid] * scale
        w, h = self.sizes[pid]
        images, Ks, poses = [], [], []
        for v in views:
            path = self._path(self.layout.image_file, pid, v)
            img = read_image(path)
            if img.shape[:2] != (h, w):
                raise MochaFormatError(path, f"the image is {img.shape[1]}x{img.shape[0]}, expected {w}x{h}")
            img = to_float(img)
            if self.robust:
                img = color_jitter(img, rng)
            cam = self.cams[(pid, v)]
            T = cam.cam_T_world.copy()
            T[:3, 3] *= total
            images.append(img.transpose(2, 0, 1))
            Ks.append(cam.K.copy())
            poses.append(T)
        depth_path = self._path(self.layout.depth_file, pid, ref)
        depth = read_pfm(depth_path)
        if depth.ndim != 2 or depth.shape != (h, w):
            got = "x".join(str(s) for s in depth.shape[1::-1]) + ("" if depth.ndim == 2 else f"x{depth.shape[2]}")
            raise MochaFormatError(depth_path, f"the depth map is {got}, the images are {w}x{h}")
        lo, hi = self.cams[(pid, ref)].depth_range()
        # The range test runs in the file's units, before any scaling, so rounding cannot move a pixel
        # across the range's ends.
        mask = np.isfinite(depth) & (depth > 0) & (depth >= lo) & (depth <= hi)
        depth = np.where(mask, depth, 0.0).astype(np.float32) * np.float32(total)
        item = self._item(images, Ks, poses, lo * total, hi * total, views, depth, mask, pid, ref)
        # The schema's principal-point test (a K of another resolution) runs on the full image: a crop
        # away from the centre need not contain the principal point.
        validate_item(item, f"PID {pid} view {ref}")
        if self.crop is None:
            return item
        ch, cw = self.crop
        if self.robust:
            y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        else:
            y0, x0 = (h - ch) // 2, (w - cw) // 2
        for i in range(len(views)):
            img, Ks[i] = crop_with_K(images[i].transpose(1, 2, 0), Ks[i], x0, y0, cw, ch)
            images[i] = img.transpose(2, 0, 1)
        depth, mask = depth[y0:y0 + ch, x0:x0 + cw], mask[y0:y0 + ch, x0:x0 + cw]
        item = self._item(images, Ks, poses, lo * total, hi * total, views, depth, mask, pid, ref)
        item["meta"].update(crop_x0=x0, crop_y0=y0)
        return item

    @staticmethod
    def _item(images, Ks, poses, lo, hi, views, depth, mask, pid, ref) -> dict:
        return {
            "images": torch.from_numpy(np.ascontiguousarray(np.stack(images))),
            "intrinsics": torch.from_numpy(np.stack(Ks)).float(),
            "cam_T_world": torch.from_numpy(np.stack(poses)).float(),
            "depth_min": torch.tensor(lo, dtype=torch.float32),
            "depth_max": torch.tensor(hi, dtype=torch.float32),
            "view_ids": torch.tensor(views, dtype=torch.int64),
            "depth": torch.from_numpy(np.ascontiguousarray(depth))[None],
            "mask": torch.from_numpy(np.ascontiguousarray(mask))[None],
            "meta": {"scan": pid, "ref": ref},
        }
