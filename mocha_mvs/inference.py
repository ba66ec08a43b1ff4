"""Inference on files: the depth maps of a scan (:func:`run_mvs`) and the disparity of a rectified pair
(:func:`run_stereo`).

This is the library under ``mocha mvs`` and ``mocha stereo`` (which parse arguments and print),
``mocha demo`` and ``tools/``. Both take a loaded model or a checkpoint (a path or a bundled model's
name, see :mod:`mocha_mvs.zoo`), and inputs as paths or already read. Options are checked before
anything is read, then the inputs, then the checkpoint, so a bad option costs no loading.

:func:`run_mvs` writes, per reference view ``v`` (:func:`mvs_output_paths`):

* ``OUT/depth_est/{v:08d}.pfm``: depth in the cameras' units (mm on DTU), 0 = invalid;
* ``OUT/confidence/{v:08d}.pfm``: the head's confidence in [0, 1] (see :mod:`mocha_mvs.mvs`);
* ``OUT/depth_png/{v:08d}.png`` and ``OUT/confidence_png/{v:08d}.png``: colour-mapped previews
  (depth over the view's depth range, confidence over [0, 1]);
* ``OUT/cams/{v:08d}_cam.txt``: the camera at the resolution of the depth map (fusion needs it when the
  images were resized), with the depth range used.

Every file is written atomically; a view whose outputs all exist is skipped, so an interrupted run
resumes where it stopped. Image sizes must be multiples of 32 (:func:`target_size`).

Both run where ``device`` says (:func:`mocha_mvs.device.resolve_device`; by default where a loaded
model already is, and a checkpoint on the CPU, so a library caller's numbers do not change with the
machine; the commands default to ``auto``) under ``precision``'s autocast; inputs go to the device,
outputs come back as float32 numpy arrays.

>>> sorted(mvs_output_paths("out", 3))
['cam', 'confidence', 'confidence_png', 'depth', 'depth_png']
>>> mvs_output_paths("out", 3)["depth"]
'out/depth_est/00000003.pfm'
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from mocha_mvs.config import check_iters, resolve_iters
from mocha_mvs.device import autocast_context, autocast_dtype, cudnn_benchmark, resolve_device
from mocha_mvs.errors import MochaInputError
from mocha_mvs.heads import DIVISOR

__all__ = ["MVSRun", "StereoRun", "run_mvs", "run_stereo", "mvs_output_paths", "target_size"]


@dataclass
class MVSRun:
    """What :func:`run_mvs` did.

    Attributes:
        out: the output folder, as given.
        written: reference views computed by this call, in order.
        skipped: reference views whose outputs already existed.
        size: (W, H) of the depth maps.
        views: views per depth map (reference + sources).
        iters: update iterations run.
        device, precision: where and in what autocast precision the network ran.
        iters_from_checkpoint: ``iters`` is the checkpoint's ``config.iters`` (none was given).
    """

    out: str | os.PathLike
    written: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    size: tuple[int, int] = (0, 0)
    views: int = 0
    iters: int = 0
    device: str = "cpu"
    precision: str = "fp32"
    iters_from_checkpoint: bool = False

    def summary(self) -> str:
        """One line for the user (``mocha mvs`` prints it)."""
        return (f"{self.out}: {len(self.written)} depth maps at {self.size[0]}x{self.size[1]} ({self.views} views, "
                f"{iters_text(self.iters, self.iters_from_checkpoint)}, {self.device} {self.precision}), "
                f"{len(self.skipped)} already done")


@dataclass
class StereoRun:
    """What :func:`run_stereo` computed: ``H x W`` float32 disparity (pixels, left-referenced), the
    iterations run (``iters_from_checkpoint``: the checkpoint's ``config.iters``, none was given), the
    forward's wall time (seconds, the copy back included), and where and in what autocast precision it ran."""

    disparity: np.ndarray
    iters: int
    seconds: float
    device: str = "cpu"
    precision: str = "fp32"
    iters_from_checkpoint: bool = False

    def iters_text(self) -> str:
        """``"8 iterations (the checkpoint's config.iters)"``, or ``"8 iterations"`` when they were given."""
        return iters_text(self.iters, self.iters_from_checkpoint)


def iters_text(iters: int, from_checkpoint: bool) -> str:
    """The iterations for a summary line, saying where the number comes from when it was not given:
    the CLI's help cannot quote it, since each checkpoint has its own."""
    return f"{iters} iterations" + (" (the checkpoint's config.iters)" if from_checkpoint else "")


def mvs_output_paths(out: str | os.PathLike, view: int) -> dict[str, str]:
    """The files :func:`run_mvs` writes for one reference view."""
    return {"depth": os.path.join(out, "depth_est", f"{view:08d}.pfm"),
            "confidence": os.path.join(out, "confidence", f"{view:08d}.pfm"),
            "depth_png": os.path.join(out, "depth_png", f"{view:08d}.png"),
            "confidence_png": os.path.join(out, "confidence_png", f"{view:08d}.png"),
            "cam": os.path.join(out, "cams", f"{view:08d}_cam.txt")}


def target_size(width: int, height: int, image_size: str | tuple[int, int] | None, max_size: int | None,
                where: str) -> tuple[int, int] | None:
    """(W, H) to resize to, or None to keep the files' size; raises on sizes that cannot run.

    Args:
        width, height: the files' size.
        image_size: ``"WxH"`` or (W, H): resize to exactly this.
        max_size: longest side at most this, each side rounded down to a multiple of 32.
        where: the file the size is from, for the error message.

    >>> target_size(1600, 1200, "1600x1152", None, "x"), target_size(1600, 1200, None, 800, "x")
    ((1600, 1152), (800, 576))
    """
    if image_size is not None and max_size is not None:
        raise MochaInputError("give --image-size or --max-size, not both")
    if isinstance(image_size, tuple):
        w, h = image_size
    elif image_size is not None:
        try:
            w, h = (int(s) for s in image_size.lower().split("x"))
        except ValueError:
            raise MochaInputError(f"--image-size {image_size!r}: expected WxH, e.g. 1600x1152") from None
    elif max_size is not None:
        scale = min(1.0, max_size / max(width, height))
        w = int(width * scale) // DIVISOR * DIVISOR
        h = int(height * scale) // DIVISOR * DIVISOR
    else:
        w, h = width, height
    if w < DIVISOR or h < DIVISOR or w % DIVISOR or h % DIVISOR:
        hint = "" if image_size or max_size else \
            " (resize with --image-size WxH, e.g. 1600x1152 for DTU, or --max-size N)"
        raise MochaInputError(f"{where}: image size {w}x{h} is not a multiple of {DIVISOR}{hint}")
    return None if (w, h) == (width, height) else (w, h)


def _placement(device, precision: str) -> torch.device | None:
    """The resolved device (None: where the model is) after checking ``precision``; one-line errors."""
    autocast_dtype(precision)
    return None if device is None else resolve_device(device)


def _model(model, head: str, device: torch.device | None) -> tuple[torch.nn.Module, torch.device]:
    """(model, its device): a loaded model moved to ``device`` (in place, as ``Module.to`` does) or left
    where it is; a checkpoint path or bundled name loaded on ``device`` (default the CPU), checked to be
    of ``head``."""
    if isinstance(model, torch.nn.Module):
        if device is None:
            device = next(model.parameters()).device
        return model.to(device), device
    from mocha_mvs.api import load_model

    device = torch.device("cpu") if device is None else device
    return load_model(model, device=device, expect_head=head), device


def run_mvs(model, scan, out: str | os.PathLike, *, views: int = 5, iters: int | None = None,
            ref_views: list[int] | None = None, image_size: str | tuple[int, int] | None = None,
            max_size: int | None = None, cam_num_planes: int | None = None, interval_scale: float = 1.06,
            cam_dir: str | None = None, train_scan: int | None = None, light: int = 3,
            intrinsics_scale: float | None = None, progress: bool = False, device: str | torch.device | None = None,
            precision: str = "fp32", benchmark: bool = True) -> MVSRun:
    """Depth maps and confidence of the reference views of a scan, written under ``out``.

    Args:
        model: a MoCha-MVS model, or a checkpoint (path or bundled name) of one.
        scan: a :class:`~mocha_mvs.io.scan.ScanLayout`, or a scan folder (``images/``, ``cams/`` or
            ``cams_1/``, ``pair.txt``), or a DTU training root with ``train_scan``; a folder is opened
            with :func:`mocha_mvs.io.train_scan.open_scan` and ``cam_dir``, ``train_scan``, ``light``,
            ``intrinsics_scale``.
        out: output folder (see the module's docstring).
        views: reference + source views per depth map.
        iters: update iterations (default: the checkpoint's).
        ref_views: only these reference views (default: every one of ``pair.txt``).
        image_size, max_size: resize first (:func:`target_size`); default: the files' size.
        cam_num_planes, interval_scale: how a ``DEPTH_MIN DEPTH_INTERVAL`` cam line becomes a range
            (``cam_num_planes`` None: MVSNet's 192, :data:`~mocha_mvs.io.cams.MVSNET_CAM_NUM_PLANES`).
        progress: show a progress bar (stderr).
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``; None: where ``model`` is (a checkpoint: the CPU).
        precision: ``fp32``, ``bf16`` or ``fp16`` autocast (:mod:`mocha_mvs.device`).
        benchmark: ``cudnn.benchmark`` during the run on CUDA (every view has one image size, so the
            timed algorithms are reused; :func:`mocha_mvs.device.cudnn_benchmark`); no effect elsewhere.

    Raises:
        MochaInputError, MochaFormatError: bad options, inputs or checkpoint, before anything is written.
    """
    from tqdm import tqdm

    from mocha_mvs.data.dtu import MVSTestDataset
    from mocha_mvs.io.cams import MVSNET_CAM_NUM_PLANES
    from mocha_mvs.io.images import image_size as read_size
    from mocha_mvs.io.scan import ScanLayout
    from mocha_mvs.io.train_scan import open_scan

    check_iters(iters)
    device = _placement(device, precision)
    if views < 2:
        raise MochaInputError(f"--views must be >= 2 (a reference and a source), got {views}")
    layout = scan if isinstance(scan, ScanLayout) else open_scan(
        scan, train_scan=train_scan, light=light, cam_dir=cam_dir, intrinsics_scale=intrinsics_scale)
    model, device = _model(model, "mocha_mvs", device)
    dataset = MVSTestDataset([layout], num_views=views, ref_views=ref_views,
                             pixel_center=model.config.k_scaling == "pixel_center",
                             cam_num_planes=MVSNET_CAM_NUM_PLANES if cam_num_planes is None else cam_num_planes,
                             interval_scale=interval_scale)
    if ref_views is not None:
        unknown = sorted(set(ref_views) - set(layout.pairs.refs))
        if unknown:
            raise MochaInputError(f"{layout.root}/pair.txt: no reference view {unknown[0]} (--ref-views)")
    if len(dataset) == 0:
        raise MochaInputError(f"{layout.root}: no reference view to run")
    first = layout.images[dataset.metas[0][1]]
    w0, h0 = read_size(first)
    dataset.image_size = target_size(w0, h0, image_size, max_size, first)
    from_checkpoint = iters is None
    iters = resolve_iters(model.config, iters)

    run = MVSRun(out=out, size=dataset.image_size or (w0, h0), views=views, iters=iters, device=str(device),
                 precision=precision, iters_from_checkpoint=from_checkpoint)
    todo = []  # dataset indices
    for i, (_, ref, _) in enumerate(dataset.metas):
        if all(os.path.isfile(p) for p in mvs_output_paths(out, ref).values()):
            run.skipped.append(ref)
        else:
            todo.append(i)
    bar = tqdm(todo, desc="mocha mvs", unit="view", disable=not progress)
    with cudnn_benchmark(device, enabled=benchmark):
        for i in bar:
            item = dataset[i]
            ref = int(item["view_ids"][0])
            bar.set_postfix(view=ref)
            _mvs_view(model, item, iters, device, precision, out, run)
    return run


def _mvs_view(model, item: dict, iters: int, device: torch.device, precision: str, out, run: MVSRun) -> None:
    """One reference view of :func:`run_mvs`: the forward on ``device``, the files written."""
    from mocha_mvs.io.cams import CamFile, DepthLine, write_cam
    from mocha_mvs.io.images import write_image
    from mocha_mvs.io.pfm import write_pfm
    from mocha_mvs.viz import colourise

    ref = int(item["view_ids"][0])
    with torch.inference_mode(), autocast_context(precision, device):
        # The range goes in as float64: the head converts the final index to depth in float64.
        pred = model(item["images"][None].to(device), item["intrinsics"][None].to(device),
                     item["cam_T_world"][None].to(device), item["depth_min"][None].to(device, torch.float64),
                     item["depth_max"][None].to(device, torch.float64), iters=iters)
        depth = pred.depth[0, 0].float().cpu().numpy()
        conf = pred.confidence[0, 0].float().cpu().numpy()
    lo, hi = float(item["depth_min"]), float(item["depth_max"])
    paths = mvs_output_paths(out, ref)
    write_pfm(paths["depth"], depth)
    write_pfm(paths["confidence"], conf)
    write_image(paths["depth_png"], colourise(depth, lo, hi, depth > 0))
    write_image(paths["confidence_png"], colourise(conf, 0.0, 1.0))
    write_cam(paths["cam"], CamFile(K=item["intrinsics"][0].double().numpy(),
                                    cam_T_world=item["cam_T_world"][0].double().numpy(),
                                    depth_line=DepthLine.MIN_MAX, depth_min=lo, depth_max=hi))
    run.written.append(ref)


def _image(image, side: str) -> tuple[np.ndarray, str]:
    """An ``H x W x 3`` uint8 RGB image and its name for messages (the path, or ``side``)."""
    if isinstance(image, np.ndarray):
        return image, side
    from mocha_mvs.io.images import read_image

    return read_image(image), os.fspath(image)


def run_stereo(model, left, right, *, iters: int | None = None, device: str | torch.device | None = None,
               precision: str = "fp32", benchmark: bool = False) -> StereoRun:
    """Left-referenced disparity of a rectified pair.

    Args:
        model: a MoCha-Stereo model, or a checkpoint (path or bundled name) of one.
        left, right: image paths, or ``H x W x 3`` RGB arrays (values 0..255) of one size.
        iters: update iterations (default: the checkpoint's).
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``; None: where ``model`` is (a checkpoint: the CPU).
        precision: ``fp32``, ``bf16`` or ``fp16`` autocast (:mod:`mocha_mvs.device`).
        benchmark: ``cudnn.benchmark`` during the forward on CUDA. Off by default: one pair is one
            forward, and the feature network's convolutions would each be timed for a single use (only
            the update operator repeats its shapes); worth it for many pairs of one size.

    Raises:
        MochaInputError, MochaFormatError: bad options, images of two sizes, or a bad checkpoint.
    """
    check_iters(iters)
    device = _placement(device, precision)
    left, left_name = _image(left, "left")
    right, right_name = _image(right, "right")
    if left.shape != right.shape:
        raise MochaInputError(f"{left_name} is {left.shape[1]}x{left.shape[0]} but {right_name} is "
                              f"{right.shape[1]}x{right.shape[0]}; a rectified pair has one size")
    model, device = _model(model, "mocha_stereo", device)
    from_checkpoint = iters is None
    iters = resolve_iters(model.config, iters)

    def to_tensor(a: np.ndarray) -> torch.Tensor:  # H x W x 3 -> 1 x 3 x H x W
        return torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None].to(device, torch.float32)

    t0 = time.perf_counter()
    with torch.inference_mode(), cudnn_benchmark(device, enabled=benchmark), autocast_context(precision, device):
        disp = model(to_tensor(left), to_tensor(right), iters=iters).estimate[0, 0].float().cpu().numpy()
    return StereoRun(disparity=disp, iters=iters, seconds=time.perf_counter() - t0, device=str(device),
                     precision=precision, iters_from_checkpoint=from_checkpoint)
