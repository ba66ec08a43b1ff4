"""Photos -> fused point cloud (and a mesh) in one call (``mocha reconstruct``).

The stages are the library functions under the single commands, with their defaults:
:func:`mocha_mvs.custom.sfm.run_sfm` (``mocha sfm``: ``OUT/sparse``, ``OUT/undistorted``, ``OUT/scan``),
:func:`mocha_mvs.inference.run_mvs` (``mocha mvs``: ``OUT/mvs``), :func:`mocha_mvs.fusion.fuse.fuse_to_ply`
(``mocha fuse``: ``OUT/fused.ply``) and, with ``mesh``, :func:`mocha_mvs.mesh.poisson_mesh`
(``OUT/mesh.ply``). Each stage is skipped when its output exists (``run_mvs`` skips finished views
itself), so a rerun after an interruption continues where it stopped; delete a stage's output to redo it.
A new ``OUT`` is built as ``OUT.partial`` and renamed at the end (:func:`mocha_mvs.custom.sfm.staged_output`):
a failed run leaves no ``OUT``, and one that failed after a stage finished keeps ``OUT.partial`` to resume.

The photos are used with their longest side at most ``max_size`` (:data:`DEFAULT_MAX_SIZE`), the
depth maps at the scan's size rounded down to multiples of 32 (``mocha mvs --max-size``). The bundled
``mvs-tiny-synth`` model's confidence is not calibrated, so with it the fusion keeps every
geometrically consistent pixel (confidence threshold 0, as ``mocha demo``); with other weights it uses
``mocha fuse``'s 0.3.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mocha_mvs.custom.sfm import check_sfm_options, run_sfm, sfm_finished_stages, sfm_paths, staged_output
from mocha_mvs.errors import MochaInputError

__all__ = ["DEFAULT_WEIGHTS", "DEFAULT_MAX_SIZE", "ReconstructResult", "reconstruct", "reconstruct_paths"]

DEFAULT_WEIGHTS = "mvs-tiny-synth"
# Full-size phone photos (4000 x 3000) would take hours per scan on a CPU: depth maps at most DTU's
# full size by default.
DEFAULT_MAX_SIZE = 1600
_UNCALIBRATED = {"mvs-tiny-synth"}  # bundled models whose confidence is not calibrated (see mocha_mvs.demo)


@dataclass
class ReconstructResult:
    """The outputs of :func:`reconstruct` and the seconds of each stage that ran."""

    out: str
    fused: str
    mesh: str | None
    num_views: int
    num_points: int
    seconds: dict[str, float] = field(default_factory=dict)
    skipped_stages: list[str] = field(default_factory=list)

    def summary(self) -> str:
        times = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())
        lines = [f"reconstruct: {self.num_views} views -> {self.fused} ({self.num_points} points)"
                 f"{f' and {self.mesh}' if self.mesh else ''}; {times}"]
        if self.skipped_stages:
            lines.append(f"reconstruct: skipped (outputs exist): {', '.join(self.skipped_stages)}")
        return "\n".join(lines)


def reconstruct_paths(out: str | os.PathLike) -> dict[str, str]:
    """Where :func:`reconstruct` writes each stage's output under ``out``."""
    out = os.fspath(out)
    return {**sfm_paths(out), "mvs": os.path.join(out, "mvs"), "fused": os.path.join(out, "fused.ply"),
            "mesh": os.path.join(out, "mesh.ply")}


def reconstruct(images_dir: str | os.PathLike, out: str | os.PathLike, *, weights: str = DEFAULT_WEIGHTS,
                max_size: int | None = None, mesh: bool = False, matcher: str = "exhaustive", overlap: int = 10,
                camera_model: str = "SIMPLE_RADIAL", single_camera: bool = False, views: int = 5,
                iters: int | None = None, conf_thresh: float | None = None, mesh_depth: int | None = None,
                mesh_trim: float | None = None, threads: int | None = None, deterministic: bool = True,
                progress: bool = True,
                device: str = "auto", precision: str = "fp32",
                say: Callable[[str], None] = print) -> ReconstructResult:
    """Run sfm -> import -> mvs -> fuse (-> mesh) under ``out`` (see the module docstring).

    Args:
        weights: MVS checkpoint path or bundled name.
        max_size: longest image side for SfM features, the scan and the depth maps (None:
            :data:`DEFAULT_MAX_SIZE`; smaller photos keep their size).
        mesh: also write a trimmed Poisson surface.
        matcher, overlap, camera_model, single_camera: as :func:`~mocha_mvs.custom.sfm.run_sfm` (``overlap``:
            the sequential matcher's neighbours per image).
        views, iters: as :func:`~mocha_mvs.inference.run_mvs` (reference + sources per depth map).
        conf_thresh: fusion confidence threshold (default: 0 for uncalibrated bundled models, else 0.3).
        mesh_depth, mesh_trim: Poisson octree depth and density quantile (:mod:`mocha_mvs.mesh`).
        threads: CPU threads for every stage (default: all; SfM's features, matching and mapping take one
            unless ``deterministic`` is False).
        deterministic: as :func:`~mocha_mvs.custom.sfm.run_sfm`; the depth maps and the fusion repeat
            themselves on the same machine and thread count anyway.
        progress: progress bar for the depth maps.
        device, precision: where the depth maps and the fusion run, and the network's autocast dtype
            (:mod:`mocha_mvs.device`; SfM and the mesh run on the CPU whatever is chosen).
    """
    import torch

    from mocha_mvs import zoo
    from mocha_mvs.device import autocast_dtype, resolve_device

    # Refused before SfM spends minutes: an unavailable GPU or an unknown precision.
    torch_device = resolve_device(device)
    autocast_dtype(precision)
    if threads:
        torch.set_num_threads(int(threads))
    weights_file = zoo.resolve(weights)
    if not os.path.isfile(weights_file):
        raise MochaInputError(f"{weights_file}: checkpoint not found (bundled: {', '.join(zoo.model_names())})")
    max_size = DEFAULT_MAX_SIZE if max_size is None else int(max_size)
    if conf_thresh is None:
        conf_thresh = 0.0 if weights in _UNCALIBRATED else 0.3
    check_sfm_options(os.fspath(images_dir), os.fspath(out), matcher, camera_model, max_size, overlap)
    final = reconstruct_paths(out)
    with staged_output(out, _finished_stages, say=say) as work:
        result = _stages(images_dir, work, weights, weights_file, max_size, mesh, matcher, overlap, camera_model,
                         single_camera, views, iters, conf_thresh, mesh_depth, mesh_trim, threads, deterministic,
                         progress, torch_device, precision, say)
    result.out, result.fused = os.fspath(out), final["fused"]
    result.mesh = final["mesh"] if mesh else None
    return result


def _finished_stages(out: str) -> list[str]:
    paths = reconstruct_paths(out)
    done = [f"sfm {s}" for s in sfm_finished_stages(out)]
    depth = os.path.join(paths["mvs"], "depth_est")
    if os.path.isdir(depth) and os.listdir(depth):
        done.append("mvs (some or all views)")
    done += [s for s in ("fused", "mesh") if os.path.isfile(paths[s])]
    return done


def _stages(images_dir, out, weights, weights_file, max_size, mesh, matcher, overlap, camera_model, single_camera,
            views, iters, conf_thresh, mesh_depth, mesh_trim, threads, deterministic, progress, torch_device,
            precision, say) -> ReconstructResult:
    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import console_log, fuse_to_ply
    from mocha_mvs.inference import run_mvs
    from mocha_mvs.io.images import image_size
    from mocha_mvs.io.ply import read_ply
    from mocha_mvs.io.scan import find_scan
    from mocha_mvs.mesh import DEFAULT_POISSON_DEPTH, DEFAULT_TRIM_QUANTILE, poisson_mesh

    paths = reconstruct_paths(out)
    result = ReconstructResult(out=os.fspath(out), fused=paths["fused"], mesh=paths["mesh"] if mesh else None,
                               num_views=0, num_points=0)
    start = time.perf_counter()

    t0 = time.perf_counter()
    sfm = run_sfm(images_dir, out, matcher=matcher, overlap=overlap, max_size=max_size, camera_model=camera_model,
                  single_camera=single_camera, threads=threads, deterministic=deterministic, staged=False, say=say)
    if sfm.seconds:
        result.seconds["sfm"] = time.perf_counter() - t0
    result.skipped_stages += [f"sfm {s}" for s in sfm.skipped_stages]

    scan = find_scan(paths["scan"])
    result.num_views = len(scan.view_ids)
    longest = max(max(image_size(scan.images[v])) for v in scan.view_ids)
    longest = min(longest, max_size)  # also for a scan made earlier by mocha sfm without --max-size
    t0 = time.perf_counter()
    say(f"mvs: depth maps of {result.num_views} views ({weights}) ...")
    mvs = run_mvs(weights_file, scan, paths["mvs"], views=views, iters=iters, max_size=longest,
                  progress=progress, device=torch_device, precision=precision)
    result.seconds["mvs"] = time.perf_counter() - t0
    say(mvs.summary())

    if os.path.isfile(paths["fused"]):
        result.skipped_stages.append("fuse")
    else:
        t0 = time.perf_counter()
        fused = fuse_to_ply(paths["scan"], paths["mvs"], paths["fused"], config=FusionConfig(conf_thresh=conf_thresh),
                            device=torch_device, log=console_log(quiet=True))
        result.seconds["fuse"] = time.perf_counter() - t0
        result.num_points = int(fused.points)
        say(fused.summary())

    if not result.num_points:
        result.num_points = len(read_ply(paths["fused"]))
    if mesh:
        if os.path.isfile(paths["mesh"]):
            result.skipped_stages.append("mesh")
        else:
            t0 = time.perf_counter()
            centres = np.array([scan.camera(v).center_world for v in scan.view_ids])
            made = poisson_mesh(paths["fused"], paths["mesh"], camera_centres=centres,
                                depth=DEFAULT_POISSON_DEPTH if mesh_depth is None else mesh_depth,
                                trim=DEFAULT_TRIM_QUANTILE if mesh_trim is None else mesh_trim,
                                threads=-1 if threads is None else int(threads))
            result.seconds["mesh"] = time.perf_counter() - t0
            say(made.summary())
    result.seconds["total"] = time.perf_counter() - start
    return result
