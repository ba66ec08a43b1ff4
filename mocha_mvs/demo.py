"""The main job end to end, as functions (``mocha demo`` is a thin wrapper).

:func:`run_mvs_demo`: render a held-out synthetic DTU-format scan (``mocha synth`` with a seed no
bundled model was trained on) -> ``mocha mvs`` with the bundled ``mvs-tiny-synth`` weights -> ``mocha
fuse`` -> the DTU evaluation against the scan's exact ground truth (STL points, ObsMask, plane),
timing each stage. :func:`run_stereo_demo`: the bundled ``stereo-tiny-synth`` model and OpenCV's
StereoSGBM on the Middlebury 2014 Motorcycle pair that scikit-image ships (already quarter size,
741 x 500, with GT disparity), scored on the same pixels.

The stages call the library under ``mocha mvs`` and ``mocha fuse`` (:func:`mocha_mvs.inference.run_mvs`,
:func:`mocha_mvs.fusion.fuse.fuse_to_ply`) with those commands' defaults, so the demo runs what a user
runs by hand; the lines those commands would print go to ``OUT/demo.log``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mocha_mvs.device import autocast_dtype, resolve_device
from mocha_mvs.errors import MochaInputError
from mocha_mvs.evaluation.mask_quality import view_counts
from mocha_mvs.io.atomic import atomic_open

if TYPE_CHECKING:
    import torch

__all__ = ["DEMO_SEED", "DEMO_SCAN", "MVSDemoResult", "StereoDemoResult", "run_mvs_demo", "run_stereo_demo",
           "depth_errors", "sgbm_disparity", "fill_holes", "mask_share"]

# The held-out scene: the bundled models were trained on seeds 101 (MVS) and 202 (stereo), see
# configs/zoo/*.yaml; mocha synth draws rig noise and scenes from (seed, scan), so seed 9001 is unseen.
DEMO_SEED = 9001
DEMO_SCAN = 1
# DTU's training size, the size mvs-tiny-synth was trained at: at 160x128 one pixel of disparity between
# neighbouring DTU views is ~12 mm of depth, at 640x512 ~3 mm, so millimetre targets need this size.
DEMO_SIZE = (640, 512)
_MARKER = "demo.json"


@dataclass
class MVSDemoResult:
    """What :func:`run_mvs_demo` measured and wrote.

    Attributes:
        acc, comp, overall: DTU accuracy, completeness and their mean (mm).
        n_points: points in the fused cloud.
        depth: per-pixel depth-map errors over all views where both GT and prediction are valid:
            ``abs_err_mm`` (mean), ``median_err_mm``, ``pct_2mm``, ``pct_4mm``, ``coverage`` (% of GT
            pixels predicted).
        seconds: wall time per stage (``synth``, ``mvs``, ``fuse``, ``eval``, ``figure``, ``total``).
        files: the main outputs by name.
    """

    acc: float
    comp: float
    overall: float
    n_points: int
    depth: dict[str, float]
    seconds: dict[str, float] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)


@dataclass
class StereoDemoResult:
    """Metrics (``stereo_metrics`` keys: epe, bad_2.0, ...) of each method on the same GT pixels."""

    size: tuple[int, int]
    metrics: dict[str, dict[str, float]]
    sgbm_density: float
    seconds: dict[str, float] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)


def _label(weights: str) -> str:
    """A model's name for figures: the bundled name, or the checkpoint's file name."""
    return os.path.basename(os.fspath(weights))


def _prepare_out(out: Path, sub: list[str]) -> None:
    """Create ``out``; a previous demo's own subfolders are cleared, anything else is refused."""
    if out.exists() and not out.is_dir():
        raise MochaInputError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    names = set(os.listdir(out))
    if names and _MARKER not in names and not names <= {"stereo", "demo.log"}:
        raise MochaInputError(f"{out}: not empty and not a previous mocha demo output; choose another --out")
    for s in sub:
        if (out / s).is_dir():
            shutil.rmtree(out / s)


def depth_errors(pred: list[np.ndarray], gt: list[np.ndarray]) -> dict[str, float]:
    """Depth-map errors pooled over views: pixels where GT > 0 and prediction > 0 (mm)."""
    errs, n_gt = [], 0
    for p, g in zip(pred, gt, strict=True):
        m = (g > 0) & (p > 0) & np.isfinite(p)
        n_gt += int((g > 0).sum())
        errs.append(np.abs(p[m] - g[m]))
    e = np.concatenate(errs) if errs else np.zeros(0)
    if e.size == 0:
        return {"abs_err_mm": float("nan"), "median_err_mm": float("nan"), "pct_2mm": float("nan"),
                "pct_4mm": float("nan"), "coverage": 0.0}
    return {"abs_err_mm": float(e.mean()), "median_err_mm": float(np.median(e)),
            "pct_2mm": float(100 * np.mean(e < 2)), "pct_4mm": float(100 * np.mean(e < 4)),
            "coverage": float(100 * e.size / max(n_gt, 1))}


def mask_share(xyz: np.ndarray, cameras: list, masks: list[np.ndarray]) -> dict[str, float]:
    """Real-data sanity figure: how well a fused cloud agrees with object masks of independent views.

    Args:
        xyz: N x 3 points (world, the cameras' unit).
        cameras: :class:`~mocha_mvs.io.cams.CamFile` per view, K at the size of that view's mask.
        masks: ``H x W`` bool object masks, one per camera.

    Returns:
        ``points_inside_all``: % of the points seen by at least one view (projecting in front of it and
        inside its image) that fall inside the mask of every view that sees them, i.e. inside the visual
        hull of those views; ``projections_inside``: % of all (point, seeing view) projections inside
        the mask; ``points_seen``: how many points at least one view sees.
    """
    seen, inside = view_counts(xyz, cameras, masks)
    any_seen = seen > 0
    return {"points_inside_all": float(100 * np.mean(inside[any_seen] == seen[any_seen])) if any_seen.any() else 0.0,
            "projections_inside": float(100 * inside.sum() / max(int(seen.sum()), 1)),
            "points_seen": int(any_seen.sum())}


def run_mvs_demo(out: str | os.PathLike, weights: str = "mvs-tiny-synth", size: tuple[int, int] = DEMO_SIZE,
                 views: int = 10, src_views: int = 5, seed: int = DEMO_SEED, iters: int | None = None,
                 threads: int | None = None, conf_thresh: float = 0.0,
                 say: Callable[[str], None] = print, *, device: str | torch.device = "cpu",
                 precision: str = "fp32") -> MVSDemoResult:
    """Synthetic scan -> depth maps -> fused cloud -> DTU evaluation, writing everything under ``out``.

    Args:
        out: output folder (created; a previous demo's outputs in it are replaced).
        weights: a bundled model's name or a checkpoint path.
        size: (W, H) of the rendered images; multiples of 32 (``mocha mvs``).
        views: cameras of the DTU-like rig to render (each is a reference view).
        src_views: views per depth map (reference + sources), ``mocha mvs --views``.
        seed: ``mocha synth`` seed of the scene (the default is held out from training).
        iters: update iterations (default: the checkpoint's).
        threads: torch CPU threads (default: torch's choice).
        conf_thresh: fusion keeps pixels with confidence above this (``mocha fuse --conf-thresh``); 0 by
            default because the bundled tiny model's confidence is not calibrated (median ~0.18).
        say: where progress lines go.
        device: where the network and fusion run (``auto``, ``cpu``, ``cuda``, ``cuda:N``).
        precision: the network's autocast precision (``fp32``, ``bf16``, ``fp16``); fusion is geometry
            and stays float32.
    """
    import torch

    from mocha_mvs import zoo
    from mocha_mvs.data.synthetic.generate import generate_scan
    from mocha_mvs.evaluation.dtu import evaluate_ply, load_dtu_ground_truth
    from mocha_mvs.evaluation.naming import DEFAULT_METHOD, official_name
    from mocha_mvs.evaluation.report import write_error_plys, write_results
    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import console_log, fuse_to_ply
    from mocha_mvs.inference import run_mvs
    from mocha_mvs.io.images import read_image, write_image
    from mocha_mvs.io.pfm import read_pfm

    device = resolve_device(device)  # a GPU that is not there fails before anything is written
    autocast_dtype(precision)
    if threads:
        torch.set_num_threads(threads)
    out = Path(out)
    weights_file = zoo.resolve(weights)
    if not os.path.isfile(weights_file):
        raise MochaInputError(f"{weights_file}: checkpoint not found (bundled: {', '.join(zoo.model_names())})")
    _prepare_out(out, ["data", "mvs", "eval"])
    with atomic_open(out / _MARKER, "w") as f:  # marks the folder as ours before anything else is written
        json.dump({"status": "running", "weights": weights, "seed": seed}, f)
    data, scan_dir, mvs_dir, eval_dir = out / "data", out / "data" / f"scan{DEMO_SCAN}", out / "mvs", out / "eval"
    fused = out / official_name(DEFAULT_METHOD, DEMO_SCAN)
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()
    with open(out / "demo.log", "w") as log:
        t0 = time.perf_counter()
        s = generate_scan(data, DEMO_SCAN, size=size, num_views=views, seed=seed, write_rig=True,
                          workers=max(1, torch.get_num_threads()))
        seconds["synth"] = time.perf_counter() - t0
        say(f"synth  {seconds['synth']:6.1f} s  held-out scan (seed {seed}): {s.num_views} views {size[0]}x{size[1]}, "
            f"objects {', '.join(s.objects[1:])}")

        t0 = time.perf_counter()
        print(run_mvs(weights_file, scan_dir, mvs_dir, views=src_views, iters=iters, device=device,
                      precision=precision).summary(), file=log)
        seconds["mvs"] = time.perf_counter() - t0
        ids = sorted(int(p.stem) for p in (mvs_dir / "depth_est").glob("*.pfm"))
        pred = [read_pfm(mvs_dir / "depth_est" / f"{v:08d}.pfm") for v in ids]
        gt = [read_pfm(data / "Depths_raw" / f"scan{DEMO_SCAN}" / f"depth_map_{v:04d}.pfm") for v in ids]
        depth = depth_errors(pred, gt)
        say(f"mvs    {seconds['mvs']:6.1f} s  {len(ids)} depth maps ({weights}); vs GT depth: median |err| "
            f"{depth['median_err_mm']:.2f} mm, mean {depth['abs_err_mm']:.2f} mm, {depth['pct_2mm']:.1f} % < 2 mm, "
            f"{depth['pct_4mm']:.1f} % < 4 mm, "
            f"{depth['coverage']:.1f} % of GT pixels")

        t0 = time.perf_counter()
        print(fuse_to_ply(scan_dir, mvs_dir, fused, config=FusionConfig(conf_thresh=conf_thresh), device=device,
                          log=console_log(file=log)).summary(), file=log)
        seconds["fuse"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        gt_eval = load_dtu_ground_truth(data, DEMO_SCAN)
        result = evaluate_ply(fused, gt_eval, seed=0, return_distances=True)
        acc_ply, comp_ply = write_error_plys(eval_dir, result, gt_eval.stl, DEFAULT_METHOD)
        write_results(eval_dir, [result.without_arrays()], {"weights": weights, "seed": seed})
        seconds["eval"] = time.perf_counter() - t0
        say(f"fuse   {seconds['fuse']:6.1f} s  {result.n_in} points -> {fused}")
        say(f"eval   {seconds['eval']:6.1f} s  DTU evaluation vs the synthetic STL: acc {result.acc:.3f} mm, "
            f"comp {result.comp:.3f} mm, overall {result.overall:.3f} mm")

        t0 = time.perf_counter()
        from mocha_mvs.viz import colourise, error_to_colour, summary_figure

        v0 = ids[0]
        image = read_image(scan_dir / "images" / f"{v0:08d}.png")
        conf = read_pfm(mvs_dir / "confidence" / f"{v0:08d}.pfm")
        lo, hi = s.test_depth_range
        g0, p0 = gt[0], pred[0]
        both = (g0 > 0) & (p0 > 0)
        err = np.abs(p0 - g0)
        e_view = depth_errors([p0], [g0])
        footer = (f"held-out synthetic scan (mocha synth seed {seed}), {_label(weights)}, view {v0}\n"
                  f"depth {lo:g}..{hi:g} mm; |error| 0..10 mm (blue..red), mean {e_view['abs_err_mm']:.2f} mm\n"
                  f"fused {result.n_in} points; DTU acc {result.acc:.2f} mm, comp {result.comp:.2f} mm, "
                  f"overall {result.overall:.2f} mm")
        figure = summary_figure([("reference image", image), ("GT depth", colourise(g0, lo, hi, g0 > 0)),
                                 ("predicted depth", colourise(p0, lo, hi, p0 > 0)),
                                 ("confidence", colourise(conf, 0.0, 1.0)),
                                 ("|error| (GT and prediction valid)", error_to_colour(err, both, 10.0)),
                                 ("|error| < 4 mm (red) of valid pixels",
                                  colourise((err < 4.0).astype(float), 0.0, 1.0, both))],
                                columns=3, scale=max(1, round(320 / size[0])), footer=footer)
        summary = out / "summary.png"
        write_image(summary, figure)
        seconds["figure"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_all
    files = {"scan": str(scan_dir), "depth": str(mvs_dir / "depth_est"), "depth_png": str(mvs_dir / "depth_png"),
             "confidence_png": str(mvs_dir / "confidence_png"), "fused": str(fused), "error_ply": str(acc_ply),
             "comp_ply": str(comp_ply), "results": str(eval_dir / "results.json"), "summary": str(summary)}
    res = MVSDemoResult(acc=result.acc, comp=result.comp, overall=result.overall, n_points=result.n_in,
                        depth=depth, seconds=seconds, files=files)
    with atomic_open(out / _MARKER, "w") as f:
        json.dump({"status": "done", "acc": res.acc, "comp": res.comp, "overall": res.overall, "n_points": res.n_points,
                   "depth": depth, "seconds": seconds, "files": files, "weights": weights, "seed": seed}, f, indent=1)
    return res


def sgbm_disparity(left: np.ndarray, right: np.ndarray, max_disp: int = 64, block: int = 5) -> np.ndarray:
    """OpenCV semi-global block matching (3-way), ``H x W`` float32 disparity; NaN where SGBM gives none.

    Args:
        left, right: ``H x W x 3`` uint8 RGB rectified pair.
        max_disp: search range, rounded up to a multiple of 16 as OpenCV requires.
    """
    import cv2

    num = int(np.ceil(max_disp / 16.0)) * 16
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=block, P1=8 * block * block,
                                 P2=32 * block * block, disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = sgbm.compute(gl, gr).astype(np.float32) / 16.0  # fixed point, 4 fractional bits
    d[d < 0] = np.nan
    return d


def fill_holes(disp: np.ndarray) -> np.ndarray:
    """Fill NaN pixels row by row with the smaller of the nearest valid disparities to the left and right.

    Holes are mostly occlusions, which belong to the background (the smaller disparity), the usual
    fill for semi-global matching (Hirschmueller 2008, section 3.5). A row without any value becomes 0.
    """
    d = np.asarray(disp, dtype=np.float64)
    h, w = d.shape
    ok = np.isfinite(d)
    cols = np.broadcast_to(np.arange(w), (h, w))
    last = np.maximum.accumulate(np.where(ok, cols, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(ok, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    from_left = np.where(last >= 0, d[rows, np.clip(last, 0, w - 1)], np.inf)
    from_right = np.where(nxt < w, d[rows, np.clip(nxt, 0, w - 1)], np.inf)
    fill = np.minimum(from_left, from_right)
    return np.where(ok, d, np.where(np.isfinite(fill), fill, 0.0))


def run_stereo_demo(out: str | os.PathLike, weights: str = "stereo-tiny-synth", iters: int | None = None,
                    threads: int | None = None, say: Callable[[str], None] = print, *,
                    device: str | torch.device = "cpu", precision: str = "fp32") -> StereoDemoResult:
    """The stereo model and StereoSGBM on skimage's Motorcycle; writes PFM/PNG disparities under ``out/stereo``.

    Both are scored on every GT pixel: SGBM's holes are filled with :func:`fill_holes` (its density and
    its bad-2 on its own pixels are printed beside). ``device`` and ``precision`` are the model's
    (:func:`mocha_mvs.inference.run_stereo`); SGBM runs on the CPU.
    """
    import torch

    from mocha_mvs.evaluation.metrics import stereo_metrics
    from mocha_mvs.inference import run_stereo
    from mocha_mvs.io.images import write_image
    from mocha_mvs.io.pfm import write_pfm
    from mocha_mvs.viz import colourise, error_to_colour, summary_figure

    try:
        import skimage.data
    except ImportError:
        raise MochaInputError("mocha demo --stereo needs scikit-image: pip install -e '.[demo]'") from None
    device = resolve_device(device)
    autocast_dtype(precision)
    if threads:
        torch.set_num_threads(threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stereo_dir = out / "stereo"
    stereo_dir.mkdir(exist_ok=True)
    seconds: dict[str, float] = {}
    left, right, gt = skimage.data.stereo_motorcycle()
    gt = gt.astype(np.float64)
    valid = np.isfinite(gt) & (gt > 0)
    h, w = gt.shape
    mocha = run_stereo(weights, left, right, iters=iters, device=device, precision=precision)
    pred = mocha.disparity
    seconds["mocha"] = mocha.seconds
    t0 = time.perf_counter()
    sgbm = sgbm_disparity(left, right, max_disp=int(np.ceil(np.nanmax(np.where(valid, gt, 0)))) + 8)
    seconds["sgbm"] = time.perf_counter() - t0
    density = float(100 * np.mean(np.isfinite(sgbm[valid])))
    metrics = {weights: stereo_metrics(pred, gt, valid), "StereoSGBM": stereo_metrics(fill_holes(sgbm), gt, valid)}
    metrics["StereoSGBM"]["bad_2.0_own_pixels"] = stereo_metrics(sgbm, gt, valid & np.isfinite(sgbm))["bad_2.0"]
    hi = float(np.max(gt[valid]))
    files = {"mocha_pfm": str(stereo_dir / "disp_mocha.pfm"), "mocha_png": str(stereo_dir / "disp_mocha.png"),
             "sgbm_png": str(stereo_dir / "disp_sgbm.png"), "gt_png": str(stereo_dir / "disp_gt.png"),
             "summary": str(stereo_dir / "summary.png")}
    write_pfm(files["mocha_pfm"], pred.astype(np.float32))
    write_image(files["mocha_png"], colourise(pred, 0.0, hi))
    write_image(files["sgbm_png"], colourise(sgbm, 0.0, hi, np.isfinite(sgbm)))
    write_image(files["gt_png"], colourise(gt, 0.0, hi, valid))
    m, sg = metrics[weights], metrics["StereoSGBM"]
    name = _label(weights)
    fig = summary_figure([("left image", left), ("GT disparity", colourise(gt, 0.0, hi, valid)),
                          (name, colourise(pred, 0.0, hi)),
                          ("StereoSGBM", colourise(sgbm, 0.0, hi, np.isfinite(sgbm))),
                          (f"{name} |error| 0..4 px", error_to_colour(np.abs(pred - gt), valid, 4.0)),
                          ("StereoSGBM |error| 0..4 px", error_to_colour(np.abs(sgbm - gt), valid & np.isfinite(sgbm),
                                                                           4.0))],
                         columns=2, scale=1,
                         footer=f"Middlebury 2014 Motorcycle (skimage, {w}x{h}): {name} EPE {m['epe']:.2f} px, "
                                f"bad-2 {m['bad_2.0']:.1f} %; StereoSGBM EPE {sg['epe']:.2f} px, bad-2 "
                                f"{sg['bad_2.0']:.1f} % (holes filled; density {density:.1f} %)")
    write_image(files["summary"], fig)
    say(f"{weights:18s} EPE {m['epe']:6.2f} px  bad-2 {m['bad_2.0']:5.1f} %  ({mocha.iters} iterations, "
        f"{mocha.device} {mocha.precision}, {seconds['mocha']:.1f} s)")
    say(f"{'StereoSGBM':18s} EPE {sg['epe']:6.2f} px  bad-2 {sg['bad_2.0']:5.1f} %  (holes filled; density "
        f"{density:.1f} %, bad-2 on its own pixels {sg['bad_2.0_own_pixels']:.1f} %; {seconds['sgbm']:.1f} s)")
    return StereoDemoResult(size=(w, h), metrics=metrics, sgbm_density=density, seconds=seconds, files=files)
