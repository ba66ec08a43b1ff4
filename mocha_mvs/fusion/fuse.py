"""Fuse the depth maps of one scan into a coloured point cloud.

For every reference view (in pair.txt order): confidence filter, geometric consistency against its
ranked sources, the mode's pass rule (``config.py``), depth averaging over the sources consistent at
the loosest level, back-projection to world coordinates and colours from the reference image, written
straight into the PLY's records (:func:`mocha_mvs.io.ply.point_buffer`): all kept in memory, or
streamed into the PLY file while the next views are checked (``fuse_scan(..., out=)``, ``sink.py``).

Two backends compute it (:func:`resolve_backend`): the numba kernels on the CPU (``cpu_path.py``,
``kernels.py``), where numba is installed, and the torch path (``consistency.py``) everywhere else and
on CUDA. Both are held to the numpy reference (``reference.py``) by the tests.

In the torch path views stream through: one reference's pixels are processed in chunks of ``chunk``
pixels against all its sources, and depth maps sit in a byte-bounded cache. What depends on the
device is :class:`DeviceSettings` (:func:`device_settings`): the chunk size, the bytes of depth maps
kept resident on the device across reference views, and pinned non_blocking uploads. The arithmetic
does not: ``dtype`` (float32, or float64) on every device, whatever precision the network ran in.
Each CUDA setting can be given on the CPU too, which is how the tests run them.

``igev`` mode first stores, per pixel, the strictness at which it stops passing
(:func:`consistency.dynamic_strictness`, or the kernels' strictness pass), bisects t on those numbers
exactly as IGEV-MVS does on its ten full re-runs, then runs the dynamic check once more at the chosen t.

:func:`fuse_to_ply` is the whole of ``mocha fuse`` for one scan: files in, one PLY out.
"""

from __future__ import annotations

import os
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from mocha_core.geometry import transform_points
from mocha_mvs.device import resolve_device
from mocha_mvs.errors import MochaInputError
from mocha_mvs.evaluation.naming import official_name
from mocha_mvs.fusion.config import DYNAMIC_LEVELS, DYNAMIC_PIXEL_BASE, DYNAMIC_REL_BASE, FusionConfig, levels_for
from mocha_mvs.fusion.consistency import (
    consistency_errors,
    dynamic_pass,
    dynamic_strictness,
    level_pass,
    ref_pixels,
    source_batch,
)
from mocha_mvs.fusion.inputs import FusionInputs, open_inputs
from mocha_mvs.fusion.sink import MemorySink, PlySink
from mocha_mvs.io.ply import POINT_RECORD, PointStream, write_ply, write_points

__all__ = ["FusionResult", "ViewStats", "FusedPly", "DeviceSettings", "fuse_scan", "fuse_to_ply", "write_cloud",
           "official_name", "console_log", "device_settings", "upload", "DEFAULT_CHUNK", "CUDA_CHUNK",
           "CUDA_RESIDENT_BYTES"]

# Reference pixels per chunk on the CPU: 64k x 10 sources keeps each S x N intermediate at 2.6 MB
# (float32), in cache on the 2-core CI machine; larger chunks were 4x slower there, smaller ones no faster.
DEFAULT_CHUNK = 1 << 16
# On CUDA a chunk has only to fill the GPU within a memory bound; caches do not matter. The checks
# hold ~12.5 S x N tensors at their peak: 50 bytes per (source, pixel) in float32, 93 in float64
# (peak RSS of consistency_errors + dynamic_pass at S = 10, N = 2^18, on the CPU; the CUDA caching
# allocator may round up). At 2^20 pixels and DTU's 10 sources that is ~0.5 GB (float32) / ~1 GB
# (float64), and each kernel runs over 10 M elements instead of 0.66 M. A 1600x1152 view (1.84 M
# pixels) then takes 2 chunks instead of 29, ~200 kernel launches instead of ~2900 (~100 a chunk).
# Not timed here (no GPU); bench/device_check.py is where it is to be measured.
CUDA_CHUNK = 1 << 20
# Depth maps kept on the GPU across reference views: a source serves ~10 references, and each was
# re-uploaded every time. DTU's 49 maps at 1600x1152 are 361 MB in float32 (723 MB in float64), so
# 1 GiB holds a whole DTU scan; larger scans keep the most recently used maps.
CUDA_RESIDENT_BYTES = 1 << 30


@dataclass
class ViewStats:
    """What happened to one reference view: pixels with depth, after confidence, fused points."""

    view: int
    valid: int
    after_confidence: int
    points: int
    sources: int


@dataclass
class FusionResult:
    """A fused cloud.

    Attributes:
        xyz: N x 3 float32 world points (mm for DTU), or None where they were streamed to ``path``.
        rgb: N x 3 uint8 colours from the reference images, or None likewise.
        pixel: N int32 flat pixel index (``y * W + x``) of each point in its reference view, or None
            unless asked for (``fuse_scan(..., keep_pixels=True)``).
        stats: one :class:`ViewStats` per reference view, in the order of the points.
        t: the t of the dynamic levels used (None in ``normal`` mode).
        vertex: the PLY records (:func:`mocha_mvs.io.ply.point_buffer`) that ``xyz`` and ``rgb`` are
            views of, or None.
        path: the PLY the points were streamed to (``fuse_scan(..., out=...)``), or None.
        finish_seconds: for a streamed PLY, the seconds from the last view's points to the file in
            place (the writes still queued, the header, the fsync).
    """

    xyz: np.ndarray | None
    rgb: np.ndarray | None
    pixel: np.ndarray | None = None
    stats: list[ViewStats] = field(default_factory=list)
    t: float | None = None
    vertex: np.ndarray | None = None
    path: str | None = None
    finish_seconds: float | None = None

    def __len__(self) -> int:
        return sum(s.points for s in self.stats)

    @property
    def view(self) -> np.ndarray:
        """N int32 reference view of each point (points are stored view after view)."""
        return np.repeat(np.array([s.view for s in self.stats], dtype=np.int32), [s.points for s in self.stats])


@dataclass(frozen=True)
class DeviceSettings:
    """How fusion uses its device.

    Attributes:
        chunk: reference pixels per batch of the consistency checks.
        resident_bytes: budget of depth maps kept on the device across reference views (0: none).
        pin: upload through page-locked memory, non_blocking (:func:`upload`).
    """

    chunk: int
    resident_bytes: int
    pin: bool


def device_settings(device: str | torch.device) -> DeviceSettings:
    """The defaults of :func:`fuse_scan` on ``device`` (a resolved device; see the constants' notes).

    >>> device_settings("cpu")
    DeviceSettings(chunk=65536, resident_bytes=0, pin=False)
    """
    if torch.device(device).type == "cuda":
        return DeviceSettings(chunk=CUDA_CHUNK, resident_bytes=CUDA_RESIDENT_BYTES, pin=True)
    # On the CPU the host cache of FusionInputs already is the working copy (from_numpy shares its
    # memory in float32): a second cache would only hold the maps twice.
    return DeviceSettings(chunk=DEFAULT_CHUNK, resident_bytes=0, pin=False)


def upload(array: np.ndarray, device: torch.device, dtype: torch.dtype, *, pin: bool) -> torch.Tensor:
    """``array`` as a ``dtype`` tensor on ``device``, converted there after the copy.

    With ``pin`` the host array is copied into page-locked memory and uploaded non_blocking: the copy
    engine moves it by DMA while the host reads and pins the next map, where from pageable memory the
    driver stages each copy synchronously. The pinned block is not reused before the copy has completed
    (PyTorch's caching host allocator records the copy's stream). The float64 conversion, when asked
    for, runs on the device, so half the bytes travel. Without ``pin`` (the CPU) a float32 array comes
    back without a copy.
    """
    host = torch.from_numpy(array)
    if pin:
        host = host.pin_memory()
    return host.to(device, non_blocking=pin).to(dtype)


class _Views:
    """Tensors of the inputs on the working device, built on demand; depth maps kept there, least
    recently used dropped first, within ``resident_bytes``."""

    def __init__(self, inputs: FusionInputs, device: torch.device, dtype: torch.dtype, *, resident_bytes: int,
                 pin: bool):
        self.inputs, self.device, self.dtype = inputs, device, dtype
        self.resident_bytes, self.pin = resident_bytes, pin
        self._resident: OrderedDict[int, torch.Tensor] = OrderedDict()
        self._resident_used = 0

    def depth(self, view: int) -> torch.Tensor:
        if view in self._resident:
            self._resident.move_to_end(view)
            return self._resident[view]
        depth = upload(self.inputs.depth(view), self.device, self.dtype, pin=self.pin)
        size = depth.numel() * depth.element_size()
        if size <= self.resident_bytes:
            self._resident[view] = depth
            self._resident_used += size
            while self._resident_used > self.resident_bytes:
                _, old = self._resident.popitem(last=False)
                self._resident_used -= old.numel() * old.element_size()
        return depth

    def confidence_keep(self, view: int, thresh: float) -> torch.Tensor:
        """H x W bool, confidence above ``thresh`` (not kept: each reference reads its own once)."""
        return upload(self.inputs.confidence(view), self.device, torch.float32, pin=self.pin) > thresh

    def resident_views(self) -> list[int]:
        """The views whose depth is on the device now, least recently used first."""
        return list(self._resident)

    def clear(self) -> None:
        self._resident.clear()
        self._resident_used = 0

    def camera(self, view: int) -> tuple[torch.Tensor, torch.Tensor]:
        K, cam_T_world = self.inputs.camera(view)
        return torch.from_numpy(np.asarray(K, dtype=np.float64)), torch.from_numpy(cam_T_world)

    def sources(self, ref: int, srcs: list[int]):
        K_ref, ref_T_world = self.camera(ref)
        cams = [self.camera(s) for s in srcs]
        depth = torch.stack([self.depth(s) for s in srcs])[:, None]  # S x 1 x H x W
        return source_batch(K_ref, ref_T_world, depth, torch.stack([c[0] for c in cams]),
                            torch.stack([c[1] for c in cams]), dtype=self.dtype)


def _keep_mask(views: _Views, config: FusionConfig, view: int) -> torch.Tensor | None:
    if not (config.uses_confidence and views.inputs.use_confidence):
        return None
    return views.confidence_keep(view, config.conf_thresh)


def _chunks(n: int, chunk: int) -> list[tuple[int, int]]:
    """(start, stop) of ``ceil(n / chunk)`` near-equal parts of ``n`` pixels, each at most ``chunk``.

    Equal parts, not ``chunk``-sized ones and a remainder: torch's CPU batched matmul (the
    back-projection in :func:`consistency_errors`) rounds by another kernel below ~67 columns, so a
    small last chunk would move its points by an ulp. With every part at least ``chunk / 2`` wide, any
    chunk of 134 or more gives the points of any other on the CPU, bit for bit (torch 2.13; the tests
    run 134, 2048, the CPU's 2^16 and CUDA's 2^20).

    >>> _chunks(10, 4)
    [(0, 3), (3, 6), (6, 10)]
    """
    if n == 0:
        return []
    parts = -(-n // chunk)
    bounds = [n * i // parts for i in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def _check_view(views: _Views, ref: int, srcs: list[int], check, chunk: int, keep) -> tuple:
    """Run ``check(errors) -> (passed, depth_sum, count)`` over one reference view in chunks.

    Returns:
        (index, depth_avg, n_valid, n_checked): flat indices of the passing pixels and their
        averaged depths, the number of pixels with depth and the number checked.
    """
    depth = views.depth(ref)
    n_valid = int((depth > 0).sum())
    ref_px = ref_pixels(depth, keep)
    if not srcs or len(ref_px) == 0:
        empty = torch.zeros(0, dtype=torch.long, device=depth.device)
        return empty, depth.new_zeros(0), n_valid, len(ref_px)
    src = views.sources(ref, srcs)
    index, depth_avg = [], []
    for start, stop in _chunks(len(ref_px), chunk):
        part = ref_px.chunk(start, stop)
        passed, depth_sum, count = check(consistency_errors(part, src))
        index.append(part.index[passed])
        depth_avg.append((part.depth[passed] + depth_sum[passed]) / (1 + count[passed]).to(depth_sum.dtype))
    return torch.cat(index), torch.cat(depth_avg), n_valid, len(ref_px)


def _igev_t(views: _Views, inputs: FusionInputs, config: FusionConfig, chunk: int,
            log: Callable[[str], None]) -> float:
    """IGEV-MVS's per-scan bisection of t (:func:`_bisect_t`) on the torch path's strictness."""
    strictness = []  # per reference view: q of its checked pixels, and its pixel count
    for ref, srcs in inputs.pairs:
        depth = views.depth(ref)
        ref_px = ref_pixels(depth)
        q = []
        if srcs and len(ref_px):
            src = views.sources(ref, srcs)
            for start, stop in _chunks(len(ref_px), chunk):
                q.append(dynamic_strictness(consistency_errors(ref_px.chunk(start, stop), src)))
        q = torch.cat(q) if q else depth.new_zeros(0)
        strictness.append((q, depth.numel()))
    return _bisect_t(strictness, config, log)


def _bisect_t(strictness: list, config: FusionConfig, log: Callable[[str], None]) -> float:
    """Keep the strictest t whose mean passing fraction is >= the target; ``strictness`` holds per
    reference view (q of its checked pixels, its pixel count), q as a tensor or an array."""
    lo, hi = config.igev_range
    t = (lo + hi) / 2
    for _ in range(config.igev_steps):
        t = (lo + hi) / 2
        bound = 10.0 ** (-t)
        fraction = float(np.mean([float((q < bound).sum()) / numel for q, numel in strictness]))
        if fraction >= config.igev_target:
            lo = t
        else:
            hi = t
    log(f"igev bisection: t = {t:.4f} (level i: {DYNAMIC_PIXEL_BASE * 10.0 ** t:.4g} * dist < i and "
        f"{DYNAMIC_REL_BASE * 10.0 ** t:.4g} * rel < i)")
    return t


BACKENDS = ("auto", "numba", "torch")


def resolve_backend(backend: str, device: torch.device) -> str:
    """``auto``: the numba kernels on the CPU where numba is installed, else the torch path.

    Raises:
        MochaInputError: ``numba`` asked for on CUDA or without numba installed.
    """
    from mocha_mvs.fusion.cpu_path import numba_available

    if backend not in BACKENDS:
        raise MochaInputError(f"fusion backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "numba" if device.type == "cpu" and numba_available() else "torch"
    if backend == "numba":
        if device.type != "cpu":
            raise MochaInputError(f"fusion backend numba runs on the CPU only, not on {device}; use --backend torch")
        if not numba_available():
            raise MochaInputError("fusion backend numba: numba is not installed (pip install -e '.[fast]'), or use "
                                  "--backend torch")
    return backend


def fuse_scan(inputs: FusionInputs, config: FusionConfig, *, device: str | torch.device = "cpu",
              dtype: torch.dtype = torch.float32, chunk: int | None = None, resident_bytes: int | None = None,
              pin: bool | None = None, backend: str = "auto", log: Callable[[str], None] | None = None,
              keep_pixels: bool = False, out: str | os.PathLike | None = None) -> FusionResult:
    """Fuse every reference view of ``inputs``.

    Args:
        inputs: from :func:`mocha_mvs.fusion.inputs.open_inputs`.
        config: mode and thresholds.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (:func:`mocha_mvs.device.resolve_device`).
        dtype: working dtype of the torch path's checks (float32; float64 for the equivalence tests),
            on any device, and in the numba kernels.
        chunk, resident_bytes, pin: the torch path's :class:`DeviceSettings`; None: the device's
            default (:func:`device_settings`). On the CPU the points do not depend on them, bit for
            bit, for any chunk of 134 pixels or more (:func:`_chunks`).
        backend: ``auto``, ``numba`` (:mod:`mocha_mvs.fusion.cpu_path`, CPU only) or ``torch``
            (:func:`resolve_backend`).
        log: receives one line per event worth telling the user (warnings included).
        keep_pixels: also return each point's pixel index (4 bytes a point; for tests and analysis).
        out: stream the points into this binary PLY (atomic: it appears complete, or not at all) while
            the views are checked, instead of returning them (:class:`mocha_mvs.fusion.sink.PlySink`):
            the disk writes during the checks, and memory holds two views' points, not the scan's.

    Raises:
        MochaInputError: bad inputs, a GPU asked for where there is none, or no point survived in any view.
    """
    log = log or (lambda msg: None)
    device = resolve_device(device)
    backend = resolve_backend(backend, device)
    if out is not None and keep_pixels:
        raise ValueError("keep_pixels needs the points in memory, not streamed to out")
    stats: list[ViewStats] = []

    def record(ref: int, srcs: list[int], n_valid: int, n_checked: int, points: int) -> None:
        stats.append(ViewStats(view=ref, valid=n_valid, after_confidence=n_checked, points=points,
                               sources=len(srcs)))
        if not srcs:
            log(f"warning: view {ref} has no source views in pair.txt; it contributes no points")
        elif points == 0:
            log(f"warning: view {ref}: no pixel survived fusion ({n_valid} with depth, {n_checked} after the "
                "confidence filter)")

    def fuse(sink) -> tuple[float | None, int]:
        if backend == "numba":
            t, n = _fuse_numba(inputs, config, dtype, sink, record, log)
        else:
            t, n = _fuse_torch(inputs, config, device, dtype, chunk, resident_bytes, pin, sink, record, log)
        inputs.clear_cache()
        if n == 0:
            raise MochaInputError(f"{inputs.depth_dir}: no point survived fusion in any of the {len(inputs.pairs)} "
                                  f"reference views (mode {config.mode}); check the depth maps, the cameras and "
                                  "the confidence threshold")
        return t, n

    if out is not None:
        with PointStream(out, POINT_RECORD) as stream:
            t, n = fuse(PlySink(stream, inputs.size[0] * inputs.size[1]))
            finished = time.perf_counter()
        return FusionResult(xyz=None, rgb=None, stats=stats, t=t, path=os.fspath(out),
                            finish_seconds=time.perf_counter() - finished)
    # Output records sized for every pixel of every reference view: np.empty only reserves address
    # space, and pages become resident as points are written, so RSS follows the real point count.
    # (Per-view arrays concatenated at the end sat in the malloc heap and doubled the peak.) They are
    # the PLY's records, so writing the file copies nothing.
    sink = MemorySink(len(inputs.pairs) * inputs.size[0] * inputs.size[1], keep_pixels=keep_pixels)
    t, n = fuse(sink)
    vertex = sink.vertex[:n]
    return FusionResult(xyz=vertex["xyz"], rgb=vertex["rgb"], pixel=sink.pixels[:n] if keep_pixels else None,
                        stats=stats, t=t, vertex=vertex)


def _fuse_numba(inputs: FusionInputs, config: FusionConfig, dtype: torch.dtype, sink, record, log) -> tuple:
    from mocha_mvs.fusion import cpu_path

    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"fusion dtype must be float32 or float64, got {dtype}")
    np_dtype = np.float64 if dtype == torch.float64 else np.float32

    pool = cpu_path.DepthPool(inputs, capacity=cpu_path.pool_capacity(inputs))
    t = None
    if config.mode == "igev":
        t = _bisect_t(cpu_path.view_strictness(inputs, pool, dtype=np_dtype), config, log)
    elif config.mode == "dynamic":
        t = config.dynamic_t
    n = cpu_path.fuse_views(inputs, config, t, pool, sink=sink, record=record, dtype=np_dtype)
    return t, n


def _fuse_torch(inputs: FusionInputs, config: FusionConfig, device, dtype, chunk, resident_bytes, pin, sink, record,
                log) -> tuple:
    defaults = device_settings(device)
    chunk = defaults.chunk if chunk is None else chunk
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    views = _Views(inputs, device, dtype, resident_bytes=defaults.resident_bytes if resident_bytes is None
                   else resident_bytes, pin=defaults.pin if pin is None else pin)
    t = None
    if config.mode == "normal":
        level = levels_for(config)

        def check(errors):
            return level_pass(errors, level)
    else:
        t = _igev_t(views, inputs, config, chunk, log) if config.mode == "igev" else config.dynamic_t
        scale_px, scale_rel = DYNAMIC_PIXEL_BASE * 10.0**t, DYNAMIC_REL_BASE * 10.0**t

        def check(errors):
            return dynamic_pass(errors, scale_px, scale_rel, DYNAMIC_LEVELS)

    n = 0
    for ref, srcs in inputs.pairs:
        keep = _keep_mask(views, config, ref)
        index, depth_avg, n_valid, n_checked = _check_view(views, ref, srcs, check, chunk, keep)
        image = inputs.image(ref)
        m = int(index.numel()) if srcs else 0
        record(ref, srcs, n_valid, n_checked, m)
        if m == 0:
            continue
        K, cam_T_world = views.camera(ref)
        w = inputs.size[1]
        pix = torch.stack([index % w, torch.div(index, w, rounding_mode="floor")]).to(torch.float64)  # 2 x M
        rays = torch.linalg.solve(K, torch.cat([pix, torch.ones_like(pix[:1])]).cpu())  # 3 x M
        # inv, not invert_pose: see consistency.source_batch (6-decimal rotations).
        world_T_cam = torch.linalg.inv(cam_T_world)[None]
        points = transform_points(world_T_cam, (rays * depth_avg.cpu().double())[None])[0]  # 3 x M
        xyz, rgb, pixels = sink.reserve(m)
        xyz[:] = points.T.numpy()
        flat = index.cpu().numpy()
        rgb[:] = image.reshape(-1, 3)[flat]
        if pixels is not None:
            pixels[:] = flat
        sink.commit(m)
        n += m
    views.clear()
    return t, n


def write_cloud(path: str | os.PathLike, result: FusionResult, normals: np.ndarray | None = None) -> None:
    """Write the fused cloud as binary PLY (xyz, rgb, optional normals), atomically.

    Without normals the result's own records are written, with no copy.
    """
    if normals is None and result.vertex is not None:
        write_points(path, result.vertex)
    else:
        write_ply(path, result.xyz, rgb=result.rgb, normals=normals)


def console_log(*, quiet: bool = False, file=None) -> Callable[[str], None]:
    """A ``log`` for :func:`fuse_scan` / :func:`fuse_to_ply` as ``mocha fuse`` prints: warnings to stderr,
    other lines to ``file`` (default: stdout at the time of the call) unless ``quiet``."""

    def log(msg: str) -> None:
        if msg.startswith("warning"):
            print(msg, file=sys.stderr)
        elif not quiet:
            print(msg, file=sys.stdout if file is None else file)

    return log


@dataclass
class FusedPly:
    """What :func:`fuse_to_ply` wrote: the cloud (before post-processing), the points in the file, and
    the device the checks ran on."""

    path: str | os.PathLike
    label: str
    mode: str
    result: FusionResult
    points: int
    seconds: float
    device: str = "cpu"

    def summary(self) -> str:
        """One line for the user (``mocha fuse`` prints it)."""
        t = "" if self.result.t is None else f", t = {self.result.t:.4g}"
        return (f"{self.label}: {self.points} points from {len(self.result.stats)} reference views (mode {self.mode}"
                f"{t}) in {self.seconds:.1f} s on {self.device} -> {self.path}")


def fuse_to_ply(scan_dir: str | os.PathLike, depth_dir: str | os.PathLike, out: str | os.PathLike, *,
                config: FusionConfig | None = None, cam_dir: str | None = None,
                pair_path: str | os.PathLike | None = None, rescale: str = "no", train_scan: int | None = None,
                light: int = 3, intrinsics_scale: float | None = None, device: str | torch.device = "cpu",
                dtype: torch.dtype = torch.float32, backend: str = "auto", voxel: float | None = None,
                outlier_neighbors: int | None = None,
                outlier_std: float = 2.0, normals: bool = False, label: str | None = None,
                log: Callable[[str], None] | None = None) -> FusedPly:
    """Fuse one scan's depth maps (``mocha mvs`` output) into a binary PLY, written atomically.

    Args:
        scan_dir, depth_dir, cam_dir, pair_path, rescale, train_scan, light, intrinsics_scale: the
            inputs, as :func:`mocha_mvs.fusion.inputs.open_inputs`; confidence maps are read unless
            ``config.conf_thresh`` is None.
        out: the PLY file (replaced if it exists).
        config: mode and thresholds (default: :class:`FusionConfig`'s, dynamic mode).
        device, dtype, backend: as :func:`fuse_scan` (the device's chunk size, resident maps and uploads:
            :func:`device_settings`).
        voxel, outlier_neighbors, outlier_std, normals: Open3D post-processing
            (:func:`mocha_mvs.fusion.postprocess.postprocess`); none by default.
        label: the scan's name in messages (default: the scan folder's name).
        log: receives warnings (starting with ``warning``) and notes.

    Raises:
        MochaInputError: bad inputs, a GPU asked for where there is none, or no point survived in any view.
    """
    config = FusionConfig() if config is None else config
    label = os.path.basename(os.path.normpath(scan_dir)) if label is None else label
    log = log or (lambda msg: None)
    device = resolve_device(device)  # before anything is read
    start = time.perf_counter()
    inputs = open_inputs(scan_dir, depth_dir, cam_dir=cam_dir, pair_path=pair_path, num_src=config.num_src,
                         confidence="ignore" if config.conf_thresh is None else "auto", rescale=rescale,
                         train_scan=train_scan, light=light, intrinsics_scale=intrinsics_scale)
    if not inputs.use_confidence and config.uses_confidence:
        log(f"{label}: no confidence/ folder in {depth_dir}: fusing without confidence filtering")
    if not (voxel or outlier_neighbors or normals):
        result = fuse_scan(inputs, config, device=device, dtype=dtype, backend=backend, log=log, out=out)
        return FusedPly(path=out, label=label, mode=config.mode, result=result, points=len(result),
                        seconds=time.perf_counter() - start, device=str(device))
    from mocha_mvs.fusion.postprocess import postprocess

    result = fuse_scan(inputs, config, device=device, dtype=dtype, backend=backend, log=log)
    centres = np.array([inputs.layout.camera(v).center_world for v in inputs.views])
    xyz, rgb, point_normals = postprocess(result.xyz, result.rgb, voxel=voxel, outlier_neighbors=outlier_neighbors,
                                          outlier_std=outlier_std, normals=normals, camera_centres=centres)
    write_ply(out, xyz, rgb=rgb, normals=point_normals)
    return FusedPly(path=out, label=label, mode=config.mode, result=result, points=len(xyz),
                    seconds=time.perf_counter() - start, device=str(device))
