"""Write one synthetic scan (or a set of scans) in the DTU training, test, evaluation and stereo layouts.

Seeds: the rig depends on ``seed`` only (DTU's rig is the same for every scan, and ``Cameras/`` is
shared); the scene of scan N on ``(seed, N)``; sensor noise on ``(seed, N, view)``. The same
arguments give byte-identical files.

Training-data options (``lights``, ``train_only``, ``baseline_range``) only leave files out or, for
the baseline, draw from a stream of its own: every file that is written has the bytes a default run
writes for it.

Depth lines (every choice is in ``docs/SYNTHETIC.md``):

* ``scan{N}/cams/``: ``DEPTH_MIN DEPTH_MAX`` = the scan's GT depth range over all its views, widened by
  ``DEPTH_MARGIN_MM`` on both sides and rounded outwards to whole mm.
* ``Cameras/`` and ``Cameras/train/``: ``DEPTH_MIN DEPTH_INTERVAL`` (MVSNet) for the rig's workspace,
  the depth range of every point of the table square and of the object cylinder that any view sees,
  widened by the same margin plus the 5 mm sampling step; the interval spreads it over
  MVSNet's 192 planes, ``(max - min) / 191``. It bounds the GT depth of every scan, as DTU's
  ``425 2.5`` does.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from mocha_core.geometry import scale_intrinsics
from mocha_mvs.data.synthetic import layouts as L
from mocha_mvs.data.synthetic.evalgt import (
    OBS_RES_MM,
    STL_MIN_DIST_MM,
    greedy_thin,
    ground_plane,
    observation_mask,
    sample_surface,
)
from mocha_mvs.data.synthetic.matfile import write_mat
from mocha_mvs.data.synthetic.render import LIGHTS, NUM_LIGHTS, TEST_LIGHT, Renderer
from mocha_mvs.data.synthetic.rig import Rig, make_rig
from mocha_mvs.data.synthetic.scene import (
    GROUND_HALF_MM,
    MAX_HEIGHT_MM,
    OBJECT_RADIUS_MM,
    TARGET_SCENE,
    WORLD_T_SCENE,
    make_scene,
)
from mocha_mvs.data.view_selection import project_visibility, select_views, view_selection_scores
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io.atomic import atomic_open
from mocha_mvs.io.cams import MVSNET_CAM_NUM_PLANES, CamFile, DepthLine, write_cam
from mocha_mvs.io.images import write_image
from mocha_mvs.io.pairs import write_pair
from mocha_mvs.io.pfm import write_pfm
from mocha_mvs.io.ply import write_ply

__all__ = ["ScanSummary", "DEPTH_MARGIN_MM", "STEREO_BASELINE_MM", "NUM_SOURCES", "dataset_rig", "write_rig_files",
           "generate_scan", "generate_dataset", "workspace_depth_range", "stereo_baseline"]

DEPTH_MARGIN_MM = 10.0
WORKSPACE_STEP_MM = 5.0
STEREO_BASELINE_MM = 50.0
NUM_SOURCES = 10
SPARSE_POINTS = 4000  # "SfM" points for the view-selection score of each scan
MIN_SIZE = 16


@dataclass
class ScanSummary:
    """What :func:`generate_scan` wrote.

    Attributes:
        scan: scan id N.
        root: output root.
        size: (W, H) of the images.
        num_views: views written.
        gt_depth_range: (min, max) GT depth over all views (mm).
        test_depth_range: the ``DEPTH_MIN DEPTH_MAX`` of ``scan{N}/cams/``; None with ``train_only``.
        stl_points: points in ``stl{N:03d}_total.ply``; 0 with ``train_only``.
        objects: shape names (the ground first).
        stereo: whether the stereo layout was written.
        seconds: wall time.
        lights: the lights written under ``Rectified/``.
        train_only: whether the test and evaluation layouts were skipped.
        baselines: the stereo baseline of each view (mm), empty without ``stereo``.
    """

    scan: int
    root: str
    size: tuple[int, int]
    num_views: int
    gt_depth_range: tuple[float, float]
    test_depth_range: tuple[float, float] | None
    stl_points: int
    objects: list[str] = field(default_factory=list)
    stereo: bool = False
    seconds: float = 0.0
    lights: tuple[int, ...] = tuple(range(NUM_LIGHTS))
    train_only: bool = False
    baselines: list[float] = field(default_factory=list)


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    w, h = (int(v) for v in size)
    if w < MIN_SIZE or h < MIN_SIZE or w % L.TRAIN_DEPTH_DOWNSCALE or h % L.TRAIN_DEPTH_DOWNSCALE:
        raise MochaInputError(f"--size {w}x{h}: width and height must be multiples of {L.TRAIN_DEPTH_DOWNSCALE} "
                              f"and at least {MIN_SIZE} (the training depth maps are 1/{L.TRAIN_DEPTH_DOWNSCALE} size)")
    return w, h


def _check_lights(lights) -> tuple[int, ...]:
    given = list(lights)
    ok = bool(given) and all(isinstance(v, (int, np.integer)) and 0 <= v < NUM_LIGHTS for v in given)
    if not ok or len(set(given)) != len(given):
        raise MochaInputError(f"--lights {' '.join(str(v) for v in given)}: expected distinct light indices "
                              f"0..{NUM_LIGHTS - 1}")
    return tuple(sorted(int(v) for v in given))


def _check_baseline_range(baseline_range) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in baseline_range)
    except (TypeError, ValueError):
        raise MochaInputError(f"--baseline-range {baseline_range!r}: expected two numbers LO HI (mm)") from None
    if not (0 < lo <= hi < np.inf):
        raise MochaInputError(f"--baseline-range {lo:g} {hi:g}: expected 0 < LO <= HI (mm)")
    return lo, hi


def stereo_baseline(seed: int, scan_id: int, view: int, baseline_range: tuple[float, float]) -> float:
    """The baseline (mm) of view ``view``'s stereo pair: log-uniform in ``baseline_range``.

    Drawn from its own stream ``(seed, scan, view, 2)`` so that the right image's noise stream
    ``(seed, scan, view, 1)`` is the same for every range; LO == HI returns LO exactly (no draw), so the
    default range gives the bytes of a fixed baseline.
    """
    lo, hi = baseline_range
    if lo == hi:
        return float(lo)
    u = np.random.default_rng([seed, scan_id, view, 2]).uniform(np.log(lo), np.log(hi))
    return float(np.clip(np.exp(u), lo, hi))  # exp(log(hi)) may round just above hi


def dataset_rig(size: tuple[int, int], num_views: int = 49, seed: int = 0) -> Rig:
    """The rig every scan of an output root shares."""
    return make_rig(_check_size(size), WORLD_T_SCENE, TARGET_SCENE, num_views=num_views, seed=seed)


def _workspace_points() -> tuple[np.ndarray, np.ndarray]:
    """(table, objects): scene-frame grids on the table square and in the object cylinder."""
    s = WORKSPACE_STEP_MM
    g = np.arange(-GROUND_HALF_MM, GROUND_HALF_MM + s / 2, s)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    table = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    r = np.arange(-OBJECT_RADIUS_MM, OBJECT_RADIUS_MM + s / 2, s)
    z = np.arange(0.0, MAX_HEIGHT_MM + s / 2, s)
    ox, oy, oz = np.meshgrid(r, r, z, indexing="ij")
    obj = np.stack([ox.ravel(), oy.ravel(), oz.ravel()], axis=1)
    obj = obj[np.hypot(obj[:, 0], obj[:, 1]) <= OBJECT_RADIUS_MM]
    return table, obj


def workspace_depth_range(rig: Rig) -> tuple[float, float]:
    """Depth range of the table and object workspace over all views, with the documented margins."""
    table, obj = _workspace_points()
    pts = WORLD_T_SCENE[:3, :3] @ np.concatenate([table, obj]).T + WORLD_T_SCENE[:3, 3:]  # 3 x N
    lo, hi = np.inf, -np.inf
    w, h = rig.size
    for T in rig.cam_T_world:
        cam = T[:3, :3] @ pts + T[:3, 3:]
        uvw = rig.K @ cam
        z = cam[2]
        u, v = uvw[0] / z, uvw[1] / z
        seen = (z > 0) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
        if seen.any():
            lo, hi = min(lo, float(z[seen].min())), max(hi, float(z[seen].max()))
    pad = DEPTH_MARGIN_MM + WORKSPACE_STEP_MM
    return float(np.floor(lo - pad)), float(np.ceil(hi + pad))


def write_rig_files(root: str | os.PathLike, rig: Rig) -> None:
    """``Cameras/``: full-size and ``train/`` cams (MVSNet depth line) and the rig's ``pair.txt``."""
    lo, hi = workspace_depth_range(rig)
    interval = (hi - lo) / (MVSNET_CAM_NUM_PLANES - 1)
    s = 1.0 / L.TRAIN_DEPTH_DOWNSCALE
    K_train = scale_intrinsics(rig.K, s, s)
    for v, T in enumerate(rig.cam_T_world):
        write_cam(L.cam_path(root, v), CamFile(K=rig.K, cam_T_world=T, depth_line=DepthLine.MIN_INTERVAL,
                                               depth_min=lo, depth_interval=interval))
        write_cam(L.train_cam_path(root, v), CamFile(K=K_train, cam_T_world=T, depth_line=DepthLine.MIN_INTERVAL,
                                                     depth_min=lo, depth_interval=interval))
    # DTU's pair.txt comes from sparse points on the objects; the rig's stand-in is the object cylinder.
    _, obj = _workspace_points()
    obj = obj[::4]  # 5 mm grid -> ~6k points: plenty for 49 x 49 scores
    pts = obj @ WORLD_T_SCENE[:3, :3].T + WORLD_T_SCENE[:3, 3]
    visible = np.stack([project_visibility(pts, rig.K, T, *rig.size) for T in rig.cam_T_world])
    write_pair(L.train_pair_path(root), select_views(view_selection_scores(rig.centers, pts, visible), NUM_SOURCES))


def _mask_png(depth: np.ndarray) -> np.ndarray:
    return np.where(depth > 0, 255, 0).astype(np.uint8)


def _write_calib(path, K: np.ndarray, width: int, height: int, baseline: float, max_disp: float) -> None:
    mat = f"[{K[0, 0]:.6f} 0 {K[0, 2]:.6f}; 0 {K[1, 1]:.6f} {K[1, 2]:.6f}; 0 0 1]"
    ndisp = int(16 * np.ceil(max(max_disp, 1.0) / 16))
    with atomic_open(path, "w") as f:
        f.write(f"cam0={mat}\ncam1={mat}\ndoffs=0\nbaseline={baseline:.6f}\nwidth={width}\nheight={height}\n"
                f"ndisp={ndisp}\n")


def _right_camera(cam_T_world: np.ndarray, baseline: float) -> np.ndarray:
    shift = np.eye(4)
    shift[0, 3] = -baseline  # the right camera sits at +baseline along the left camera's x axis
    return shift @ cam_T_world


def _write_stereo(root, scan_id: int, v: int, renderer: Renderer, rig: Rig, T: np.ndarray, left: np.ndarray,
                  depth: np.ndarray, rng: np.random.Generator, baseline: float) -> None:
    w, h = rig.size
    right_img, right_depth = renderer.render(rig.K, _right_camera(T, baseline), w, h, (LIGHTS[TEST_LIGHT],), rng)
    fb = rig.K[0, 0] * baseline
    disp0 = np.where(depth > 0, fb / np.where(depth > 0, depth, 1.0), 0.0).astype(np.float32)
    disp1 = np.where(right_depth > 0, fb / np.where(right_depth > 0, right_depth, 1.0), 0.0).astype(np.float32)
    d = L.stereo_dir(root, scan_id, v)
    write_image(d / "im0.png", left)
    write_image(d / "im1.png", right_img[0])
    write_pfm(d / "disp0GT.pfm", disp0)
    write_pfm(d / "disp1GT.pfm", disp1)
    _write_calib(d / "calib.txt", rig.K, w, h, baseline, float(max(disp0.max(), disp1.max())))


def generate_scan(out_root: str | os.PathLike, scan_id: int, size: tuple[int, int] = (400, 300),
                  num_views: int = 49, seed: int = 0, stereo: bool = False, profile: str = "default",
                  write_rig: bool = True, workers: int = 2, *, lights=tuple(range(NUM_LIGHTS)),
                  train_only: bool = False,
                  baseline_range: tuple[float, float] = (STEREO_BASELINE_MM, STEREO_BASELINE_MM)) -> ScanSummary:
    """Render scan ``scan_id`` and write it in every layout (see ``layouts.py``).

    Args:
        out_root: output root (created).
        scan_id: the N of ``scanN`` (positive).
        size: (W, H) of the images; multiples of 4.
        num_views: 2..49 views of the DTU-like rig.
        seed: global seed (rig, scenes, noise).
        stereo: also write the stereo layout.
        profile: ``default`` or ``hard`` scenes.
        write_rig: (re)write the shared ``Cameras/`` folder.
        workers: threads rendering views in parallel (the output does not depend on it).
        lights: the light indices (0..6) written under ``Rectified/``; the test and stereo layouts use
            light 3 whether or not it is among them.
        train_only: write only the training layout (and the stereo one with ``stereo``): no
            ``scan{N}/``, ``Points/``, ``ObsMask/``, and no STL sampling.
        baseline_range: (LO, HI) mm; each view's stereo pair draws its baseline log-uniformly in it
            (:func:`stereo_baseline`). The default is the fixed ``STEREO_BASELINE_MM``.

    Returns:
        :class:`ScanSummary`.
    """
    start = time.perf_counter()
    if scan_id < 1:
        raise MochaInputError(f"scan ids start at 1 (DTU numbering), got {scan_id}")
    lights = _check_lights(lights)
    baseline_range = _check_baseline_range(baseline_range)
    w, h = _check_size(size)
    root = os.fspath(out_root)
    rig = dataset_rig((w, h), num_views, seed)
    if write_rig:
        write_rig_files(root, rig)
    scene_seed = int(np.random.SeedSequence([seed, scan_id]).generate_state(1)[0])
    scene = make_scene(scene_seed, profile)
    renderer = Renderer(scene, seed=scene_seed)
    s = 1.0 / L.TRAIN_DEPTH_DOWNSCALE
    K_small = scale_intrinsics(rig.K, s, s)
    ws, hs = w // L.TRAIN_DEPTH_DOWNSCALE, h // L.TRAIN_DEPTH_DOWNSCALE
    depths = np.zeros((len(rig), h, w), dtype=np.float32)
    baselines = [stereo_baseline(seed, scan_id, v, baseline_range) for v in range(len(rig))] if stereo else []

    def one_view(v: int) -> None:
        T = rig.cam_T_world[v]
        # All 7 lights are always rendered: their sensor noise comes from one stream in light order, so
        # rendering a subset would shift the draws and change the bytes of the lights that are written.
        # The cost of a light is shading only (one shared ray cast); PNG encoding and disk are saved.
        images, depth = renderer.render(rig.K, T, w, h, LIGHTS, np.random.default_rng([seed, scan_id, v]))
        depths[v] = depth
        for light in lights:
            write_image(L.rect_path(root, scan_id, v, light), images[light])
        if not train_only:
            write_image(L.test_image_path(root, scan_id, v), images[TEST_LIGHT])
        write_pfm(L.depth_raw_path(root, scan_id, v), depth)
        write_image(L.depth_raw_visual_path(root, scan_id, v), _mask_png(depth))
        small = renderer.depth_map(K_small, T, ws, hs)
        write_pfm(L.depth_path(root, scan_id, v), small)
        write_image(L.depth_visual_path(root, scan_id, v), _mask_png(small))
        if stereo:
            _write_stereo(root, scan_id, v, renderer, rig, T, images[TEST_LIGHT], depth,
                          np.random.default_rng([seed, scan_id, v, 1]), baselines[v])

    # Views are independent (own noise stream, own files), so threads give the same bytes in any order;
    # ray casting, torch and most numpy work release the GIL.
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one_view, range(len(rig))))
    valid = depths[depths > 0]
    if valid.size == 0:
        raise MochaInputError(f"scan {scan_id}: no view sees the scene")
    gt_lo, gt_hi = float(valid.min()), float(valid.max())
    summary = ScanSummary(scan=scan_id, root=root, size=(w, h), num_views=len(rig), gt_depth_range=(gt_lo, gt_hi),
                          test_depth_range=None, stl_points=0, objects=[ob.name for ob in scene.objects],
                          stereo=stereo, lights=lights, train_only=train_only, baselines=baselines)
    if train_only:
        summary.seconds = time.perf_counter() - start
        return summary
    lo, hi = float(np.floor(gt_lo - DEPTH_MARGIN_MM)), float(np.ceil(gt_hi + DEPTH_MARGIN_MM))
    for v, T in enumerate(rig.cam_T_world):
        write_cam(L.test_cam_path(root, scan_id, v),
                  CamFile(K=rig.K, cam_T_world=T, depth_line=DepthLine.MIN_MAX, depth_min=lo, depth_max=hi))

    # Evaluation ground truth: what at least one camera sees, thinned at 0.2 mm.
    rng = np.random.default_rng([seed, scan_id, 0xE7A1])
    surface = sample_surface(scene, rng)
    seen = np.zeros(len(surface), dtype=bool)
    rest = np.arange(len(surface))  # points no view has seen yet; shrinks view by view
    for v, T in enumerate(rig.cam_T_world):
        vis = project_visibility(surface[rest], rig.K, T, w, h, depth=depths[v], rel_tol=0.005)
        seen[rest[vis]] = True
        rest = rest[~vis]
    # Thin the float32 values that are written, so the 0.2 mm spacing holds in the file.
    surface = surface[seen].astype(np.float32)
    stl = surface[greedy_thin(surface.astype(np.float64), STL_MIN_DIST_MM, rng)]
    write_ply(L.stl_path(root, scan_id), stl)
    mask, bb = observation_mask(stl.astype(np.float64))
    write_mat(L.obsmask_path(root, scan_id), {"ObsMask": mask, "BB": bb, "Res": np.array([[OBS_RES_MM]])})
    write_mat(L.plane_path(root, scan_id), {"P": ground_plane(scene)})

    # pair.txt from the scan's own "sparse points": a random subset of the STL, with occlusion.
    sparse = stl[rng.choice(len(stl), size=min(SPARSE_POINTS, len(stl)), replace=False)].astype(np.float64)
    visible = np.stack([project_visibility(sparse, rig.K, T, w, h, depth=depths[v], rel_tol=0.005)
                        for v, T in enumerate(rig.cam_T_world)])
    write_pair(L.test_pair_path(root, scan_id),
               select_views(view_selection_scores(rig.centers, sparse, visible), NUM_SOURCES))
    summary.test_depth_range = (lo, hi)
    summary.stl_points = int(len(stl))
    summary.seconds = time.perf_counter() - start
    return summary


def generate_dataset(out_root: str | os.PathLike, num_scans: int, size: tuple[int, int] = (400, 300),
                     num_views: int = 49, seed: int = 0, stereo: bool = False,
                     profile: str = "default", workers: int = 2, *, lights=tuple(range(NUM_LIGHTS)),
                     train_only: bool = False,
                     baseline_range: tuple[float, float] = (STEREO_BASELINE_MM, STEREO_BASELINE_MM),
                     ) -> list[ScanSummary]:
    """Scans 1..num_scans under one root, sharing ``Cameras/`` (options as :func:`generate_scan`)."""
    if num_scans < 1:
        raise MochaInputError(f"--scans must be at least 1, got {num_scans}")
    out = []
    for k, scan in enumerate(range(1, num_scans + 1)):
        out.append(generate_scan(out_root, scan, size, num_views, seed, stereo, profile, write_rig=(k == 0),
                                 workers=workers, lights=lights, train_only=train_only,
                                 baseline_range=baseline_range))
    return out
