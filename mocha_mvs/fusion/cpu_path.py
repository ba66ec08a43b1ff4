"""The CPU fast path of :func:`mocha_mvs.fusion.fuse.fuse_scan`: the numba kernels over a pool of depth maps.

Per reference view, one call of :func:`mocha_mvs.fusion.kernels.check_reference` checks every pixel
against every source, and one call of :func:`~mocha_mvs.fusion.kernels.emit_points` writes the
survivors into the PLY records the sink hands out (:mod:`mocha_mvs.fusion.sink`). Depth maps live in
one V x H x W float32 pool (least recently used slot replaced first, within the inputs'
``cache_bytes``), so a source is read and validated once per scan while it stays in the pool, and the
kernels index it without a copy.

The next reference view's depth maps, confidence and image are read in a background thread while the
kernels run (they release the GIL): reading is memory-bound and sleeps on the disk, the checks are
compute-bound. While the first view is read, numba is imported and the kernels loaded (:func:`_prepare`).

The torch path (``consistency.py``) is the fallback where numba is not installed, and the path on
CUDA; the tests hold both to ``reference.py``.
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import os
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from mocha_mvs.fusion.config import DYNAMIC_LEVELS, DYNAMIC_PIXEL_BASE, DYNAMIC_REL_BASE, FusionConfig, levels_for
from mocha_mvs.fusion.inputs import FusionInputs

__all__ = ["numba_available", "pixel_matrices", "DepthPool", "pool_capacity", "fuse_views", "view_strictness"]


def numba_available() -> bool:
    """Whether numba can be imported (without importing it)."""
    return importlib.util.find_spec("numba") is not None


def pixel_matrices(K_ref: np.ndarray, ref_T_world: np.ndarray, K_src: np.ndarray,
                   src_T_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The round trip's composed matrices in pixel coordinates, float64.

    Args:
        K_ref: 3 x 3; ref_T_world: 4 x 4; K_src: S x 3 x 3; src_T_world: S x 4 x 4.

    Returns:
        (fwd, back), S x 3 x 4 each: ``fwd`` maps ``d (x, y, 1)`` of the reference to ``z (u, v, 1)``
        of the source (z its camera depth, since K's last row is (0, 0, 1)), ``back`` maps
        ``d_s (u, v, 1)`` of the source to ``z' (x', y', 1)`` of the reference.
    """
    K_ref = np.asarray(K_ref, dtype=np.float64)
    K_src = np.asarray(K_src, dtype=np.float64)
    # General inverses, as consistency.source_batch: 6-decimal rotations are orthonormal to ~1e-6 only.
    src_T_ref = np.asarray(src_T_world, dtype=np.float64) @ np.linalg.inv(np.asarray(ref_T_world, dtype=np.float64))
    ref_T_src = np.linalg.inv(src_T_ref)
    fwd = np.concatenate([K_src @ src_T_ref[:, :3, :3] @ np.linalg.inv(K_ref), K_src @ src_T_ref[:, :3, 3:]], 2)
    back = np.concatenate([K_ref @ ref_T_src[:, :3, :3] @ np.linalg.inv(K_src), K_ref @ ref_T_src[:, :3, 3:]], 2)
    return np.ascontiguousarray(fwd), np.ascontiguousarray(back)


class DepthPool:
    """Validated depth maps of a scan in one V x (H + 2) x (W + 2) float32 array with a zero border,
    least recently used slot reused first.

    The border is what the kernels' bilinear samples read outside the image (zeros, as the reference),
    so they need no bounds tests. ``capacity`` slots; a view keeps its slot while it is in the pool.
    """

    def __init__(self, inputs: FusionInputs, *, capacity: int):
        self.inputs = inputs
        h, w = inputs.size
        self.array = np.zeros((capacity, h + 2, w + 2), dtype=np.float32)
        self._slots: OrderedDict[int, int] = OrderedDict()
        self._free = list(range(capacity - 1, -1, -1))

    def slot(self, view: int, locked: set[int] = frozenset()) -> int:
        """The slot holding ``view``, read into the pool if needed; slots of ``locked`` views are kept."""
        if view in self._slots:
            self._slots.move_to_end(view)
            return self._slots[view]
        if self._free:
            slot = self._free.pop()
        else:
            old = next(v for v in self._slots if v not in locked)
            slot = self._slots.pop(old)
        self.inputs.read_depth_into(view, self.array[slot, 1:-1, 1:-1])
        self._slots[view] = slot
        return slot

    def views(self) -> list[int]:
        """The views in the pool, least recently used first."""
        return list(self._slots)

    def depth(self, slot: int) -> np.ndarray:
        """H x W view of the map in ``slot`` (without the border)."""
        return self.array[slot, 1:-1, 1:-1]


def pool_capacity(inputs: FusionInputs) -> int:
    h, w = inputs.size
    per_map = 4 * (h + 2) * (w + 2)
    # Two items' views at once: the one being checked and the next one being read.
    most = 2 * max((1 + len(s) for _, s in inputs.pairs), default=1)
    return min(len(inputs.views), max(most, inputs.cache_bytes // per_map))


def _follow_torch_threads() -> None:
    """numba's threads = torch's (``--threads`` sets torch's; one setting for both)."""
    import numba
    import torch

    # OpenMP first: torch's CPU threads are OpenMP too, and numba's default order tries TBB first,
    # which warns where an older TBB is installed. Chosen at the first parallel launch; the
    # NUMBA_THREADING_LAYER environment variable still wins.
    if "NUMBA_THREADING_LAYER" not in os.environ:
        numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


def _mode_arguments(config: FusionConfig, t: float | None) -> dict:
    from mocha_mvs.fusion import kernels

    levels = DYNAMIC_LEVELS
    args = dict(pixel=0.0, rel=0.0, min_views=0, scale_px=0.0, scale_rel=0.0, level_lo=levels[0],
                level_hi=levels[-1])
    if config.mode == "normal":
        (level,) = levels_for(config)
        args.update(mode=kernels.MODE_NORMAL, pixel=level.pixel, rel=level.rel, min_views=level.min_views)
    elif t is None:
        args.update(mode=kernels.MODE_STRICTNESS, scale_px=DYNAMIC_PIXEL_BASE, scale_rel=DYNAMIC_REL_BASE)
    else:
        args.update(mode=kernels.MODE_DYNAMIC, scale_px=DYNAMIC_PIXEL_BASE * 10.0**t,
                    scale_rel=DYNAMIC_REL_BASE * 10.0**t)
    return args


class _Reader:
    """What the kernels need for one reference view, read (in a background thread) ahead of its turn."""

    def __init__(self, inputs: FusionInputs, pool: DepthPool, *, confidence_thresh: float | None, images: bool,
                 dtype: np.dtype):
        self.inputs, self.pool = inputs, pool
        self.confidence_thresh, self.images, self.dtype = confidence_thresh, images, dtype

    def __call__(self, index: int, busy: frozenset[int] = frozenset()) -> dict:
        """Item ``index``; the views in ``busy`` (those of the item the kernels work on) keep their slots."""
        ref, srcs = self.inputs.pairs[index]
        locked = {ref, *srcs, *busy}
        item = dict(ref=ref, srcs=srcs, ref_slot=self.pool.slot(ref, locked),
                    slots=np.array([self.pool.slot(s, locked) for s in srcs], dtype=np.int64))
        item["keep"] = None
        if self.confidence_thresh is not None:
            item["keep"] = self.inputs.confidence(ref) > self.confidence_thresh
        cams = [self.inputs.camera(v) for v in (ref, *srcs)]
        item["K"], item["cam_T_world"] = np.asarray(cams[0][0], dtype=np.float64), cams[0][1]
        if srcs:
            # Composed in float64, then rounded to the dtype the kernels compute in.
            fwd, back = pixel_matrices(cams[0][0], cams[0][1], np.stack([c[0] for c in cams[1:]]),
                                       np.stack([c[1] for c in cams[1:]]))
            item["fwd"], item["back"] = fwd.astype(self.dtype), back.astype(self.dtype)
        item["image"] = self.inputs.image(ref) if self.images else None
        return item


def _ahead(reader: _Reader, count: int, meanwhile: Callable[[], None] = lambda: None):
    """Yield ``reader(i)`` for i < count, each next one read while the caller works on the current one;
    ``meanwhile()`` runs while the first one is read."""
    if count == 0:
        return
    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fusion-read") as executor:
        pending = executor.submit(reader, 0)
        meanwhile()
        for i in range(count):
            item = pending.result()
            if i + 1 < count:
                # While the kernels read this item's slots, the reader replaces only other views'.
                pending = executor.submit(reader, i + 1, frozenset((item["ref"], *item["srcs"])))
            yield item


def _load_kernels(dtype: np.dtype) -> None:
    """Load the compiled kernels for ``dtype`` (a call on a 1 x 1 view): 0.6-0.8 s from numba's cache on
    the 2-core machine, done while the first view is read instead of after."""
    from mocha_mvs.fusion import kernels
    from mocha_mvs.io.ply import point_buffer

    _follow_torch_threads()
    pool = np.zeros((1, 3, 3), dtype=np.float32)
    out_pass, out_value, row_counts = np.zeros((1, 1), np.uint8), np.zeros((1, 1)), np.zeros(1, np.int64)
    matrices = np.zeros((1, 3, 4), dtype=dtype)
    # The mode is an argument, not a type: one call loads the code of every mode.
    kernels.check_reference(pool, 0, out_pass.view(bool), False, np.zeros(1, np.int64), matrices, matrices,
                            mode=kernels.MODE_NORMAL, pixel=0.0, rel=0.0, min_views=1, scale_px=0.0, scale_rel=0.0,
                            level_lo=DYNAMIC_LEVELS[0], level_hi=DYNAMIC_LEVELS[-1], out_pass=out_pass,
                            out_value=out_value, row_counts=row_counts, work=kernels.workspace(1, 1, 1, False, dtype),
                            threads=1)
    records = point_buffer(1)
    kernels.emit_points(out_pass, out_value, row_counts, np.eye(3), np.eye(4), np.zeros((1, 1, 3), np.uint8),
                        records["xyz"], records["rgb"], np.empty(0, dtype=np.int32), False)


def _prepare(inputs: FusionInputs, config: FusionConfig, t: float | None, dtype: np.dtype, *,
             strictness: bool = False) -> dict:
    """What the loop over the views needs that imports numba (kernels, mode arguments, workspace): made
    while the reader reads the first view (numba's import and cache load take ~1 s)."""
    from mocha_mvs.fusion import kernels

    _load_kernels(dtype)
    return dict(kernels=kernels, mode_args=_mode_arguments(config, t),
                work=_workspace(inputs, strictness=strictness, dtype=dtype))


def _outputs(inputs: FusionInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The per-view outputs of the check kernel (pass flags, values, row counts), reused view after view."""
    h, w = inputs.size
    return np.empty((h, w), dtype=np.uint8), np.empty((h, w), dtype=np.float64), np.empty(h, dtype=np.int64)


def _workspace(inputs: FusionInputs, strictness: bool, dtype: np.dtype) -> tuple:
    from mocha_mvs.fusion import kernels

    h, w = inputs.size
    most = max((len(s) for _, s in inputs.pairs), default=1)
    return kernels.workspace(h, w, max(most, 1), strictness, dtype)


def _check(item: dict, pool: DepthPool, mode_args: dict, out_pass, out_value, row_counts, work) -> tuple[int, int]:
    import numba

    from mocha_mvs.fusion import kernels

    keep = item["keep"]
    use_keep = keep is not None
    if not item["srcs"]:
        out_pass[:] = 0
        row_counts[:] = 0
        depth = pool.depth(item["ref_slot"])
        n_valid = int(np.count_nonzero(depth > 0))
        return n_valid, int(np.count_nonzero((depth > 0) & keep)) if use_keep else n_valid
    n_valid, n_checked = kernels.check_reference(
        pool.array, item["ref_slot"], keep if use_keep else out_pass.view(bool), use_keep, item["slots"], item["fwd"],
        item["back"], out_pass=out_pass, out_value=out_value, row_counts=row_counts, work=work,
        threads=numba.get_num_threads(), **mode_args)
    return int(n_valid), int(n_checked)


def view_strictness(inputs: FusionInputs, pool: DepthPool, *, dtype: np.dtype) -> list[tuple[np.ndarray, int]]:
    """Per reference view, (q of its checked pixels, its pixel count), as the torch path's ``_igev_t`` uses;
    checked in ``dtype`` (float32 or float64)."""
    out_pass, out_value, row_counts = _outputs(inputs)
    reader = _Reader(inputs, pool, confidence_thresh=None, images=False, dtype=dtype)
    ready = {}  # filled by _prepare while the first view is read

    def prepare() -> None:
        ready.update(_prepare(inputs, FusionConfig(mode="igev"), None, dtype, strictness=True))

    strictness = []
    for item in _ahead(reader, len(inputs.pairs), prepare):
        _check(item, pool, ready["mode_args"], out_pass, out_value, row_counts, ready["work"])
        strictness.append((out_value[out_pass.view(bool)], out_pass.size))
    return strictness


def fuse_views(inputs: FusionInputs, config: FusionConfig, t: float | None, pool: DepthPool, *, sink,
               record: Callable, dtype: np.dtype) -> int:
    """Fuse every reference view into ``sink`` (:mod:`mocha_mvs.fusion.sink`), with the checks in ``dtype``
    (float32 or float64); returns the number of points.

    ``record(ref, srcs, n_valid, n_checked, points)`` is called for each view, in pair.txt order.
    """
    out_pass, out_value, row_counts = _outputs(inputs)
    thresh = config.conf_thresh if (config.uses_confidence and inputs.use_confidence) else None
    reader = _Reader(inputs, pool, confidence_thresh=thresh, images=True, dtype=dtype)
    no_pixels = np.empty(0, dtype=np.int32)
    ready = {}  # filled by _prepare while the first view is read
    n = 0
    for item in _ahead(reader, len(inputs.pairs), lambda: ready.update(_prepare(inputs, config, t, dtype))):
        n_valid, n_checked = _check(item, pool, ready["mode_args"], out_pass, out_value, row_counts, ready["work"])
        m = int(row_counts.sum()) if item["srcs"] else 0
        if m:
            world_T_cam = np.linalg.inv(np.asarray(item["cam_T_world"], dtype=np.float64))
            xyz, rgb, pixels = sink.reserve(m)
            ready["kernels"].emit_points(out_pass, out_value, row_counts, np.linalg.inv(item["K"]), world_T_cam,
                                         item["image"], xyz, rgb, no_pixels if pixels is None else pixels,
                                         pixels is not None)
            sink.commit(m)
        record(item["ref"], item["srcs"], n_valid, n_checked, m)
        n += m
    return n
