"""Synthetic scans in the BlendedMVS low-res layout, with exact GT (``mocha synth --layout blendedmvs``).

What is written under the output root (the layout :mod:`mocha_mvs.data.blendedmvs` reads)::

    training_list.txt, validation_list.txt, all_list.txt      one PID per line, CRLF (the first release's lists)
    {PID}/blended_images/{view:08d}.jpg                      W x H RGB (JPEG, OpenCV's default quality 95)
    {PID}/blended_images/{view:08d}_masked.jpg               the same with the no-surface pixels black
    {PID}/cams/{view:08d}_cam.txt                            K for W x H, "DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX"
    {PID}/cams/pair.txt                                      up to 10 sources with a positive score
    {PID}/rendered_depth_maps/{view:08d}.pfm                 W x H GT depth (file units, 0 = no surface)

Choices (docs/DATASETS.md):

* Scenes and shading are ``mocha synth``'s (``scene.make_scene``, ``render.Renderer``, light 3); every
  scan has a rig of its own (the DTU-like rig, jittered by the scan's seed), as each BlendedMVS
  scene has its own cameras.
* **PID**: 24 hex digits drawn from (seed, scan), the form of BlendedMVS's project ids.
* **Units**: BlendedMVS scenes come in arbitrary units, so each scan's millimetres are multiplied
  by a factor log-uniform in [0.01, 10] (its own stream), applied to the depth maps, the camera
  translations and the depth lines alike; the GT stays exact up to float32 rounding.
* **Depth line**: per view, ``DEPTH_MIN`` / ``DEPTH_MAX`` = the 0.5th / 99.5th percentile of the
  view's GT depth, so about 1 % of its surface pixels lie outside the range and the reader's validity
  rule has pixels to drop; ``DEPTH_NUM`` = 192 and ``DEPTH_INTERVAL = (MAX - MIN) / NUM``, so that
  MIN + INTERVAL x NUM = MAX, as in MVSNet's 4-value cam lines (a Tanks and Temples one, Auditorium's
  ``0.367867 0.00391897 730 3.22871``, satisfies it; no BlendedMVS cam file was at hand to check). The
  reader uses MIN and MAX only, so the relation does not matter to it.
* **pair.txt**: MVSNet's view-selection score (``mocha_mvs.data.view_selection``) on points
  back-projected from the GT depth maps (occlusion-tested against every view's depth), the 10 best
  sources with a positive score each, so a view can list fewer than 10, as in the official files.
* **Lists**: the last ``round(N * 7 / 113)`` scans (at least 1) validate, as 7 of the 113 official
  scenes do; the others train; a single scan is in both lists. Names and CRLF line ends are those of
  the first dataset description (YoYo000/BlendedMVS b9a1c79); the current release renamed the
  training list ``BlendedMVS_training.txt`` and keeps CRLF in ``validation_list.txt`` only, which the
  reader also accepts (:data:`mocha_mvs.data.blendedmvs.LIST_ALIASES`).

Seeds: the scene, rig, units and sensor noise of scan N depend on (seed, N) only, so the same
arguments give the same bytes, whatever ``workers``.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocha_mvs.data.synthetic.generate import dataset_rig
from mocha_mvs.data.synthetic.render import LIGHTS, TEST_LIGHT, Renderer
from mocha_mvs.data.synthetic.scene import make_scene
from mocha_mvs.data.view_selection import project_visibility, select_views, view_selection_scores
from mocha_mvs.errors import MochaInputError
from mocha_mvs.io.atomic import atomic_write_bytes
from mocha_mvs.io.cams import MVSNET_CAM_NUM_PLANES, CamFile, DepthLine, write_cam
from mocha_mvs.io.images import write_image
from mocha_mvs.io.pairs import ViewPairs, write_pair
from mocha_mvs.io.pfm import write_pfm

__all__ = ["DEFAULT_SIZE", "BlendedMVSScanSummary", "scan_pid", "image_path", "masked_image_path", "cam_path",
           "pair_path", "depth_path", "list_path", "write_blendedmvs_scan", "write_blendedmvs_set", "UNIT_RANGE",
           "RANGE_PERCENTILES", "LIST_NAMES"]

DEFAULT_SIZE = (768, 576)  # the low-res release's images
UNIT_RANGE = (0.01, 10.0)  # file units per mm, log-uniform per scan
RANGE_PERCENTILES = (0.5, 99.5)
NUM_SOURCES = 10
POINTS_PER_VIEW = 400  # back-projected "sparse points" per view for the view-selection score
LIST_NAMES = ("training_list.txt", "validation_list.txt", "all_list.txt")
VALIDATION_SHARE = 7 / 113  # the official split: 7 of 113 scenes validate


@dataclass
class BlendedMVSScanSummary:
    """What :func:`write_blendedmvs_scan` wrote.

    Attributes:
        scan: the scan number N (1-based; it seeds the scan).
        pid: the scan's folder name.
        size: (W, H) of the images.
        num_views: views written.
        unit: file units per mm.
        depth_range: (min, max) of the views' DEPTH_MIN / DEPTH_MAX (file units).
        objects: shape names (the ground first).
        seconds: wall time.
    """

    scan: int
    pid: str
    size: tuple[int, int]
    num_views: int
    unit: float
    depth_range: tuple[float, float]
    objects: list[str] = field(default_factory=list)
    seconds: float = 0.0


def _seed(seed: int, scan: int, stream: int) -> int:
    return int(np.random.SeedSequence([seed, scan, stream]).generate_state(1)[0])


def scan_pid(seed: int, scan: int) -> str:
    """The PID of scan ``scan``: 24 lowercase hex digits, deterministic in (seed, scan)."""
    words = np.random.SeedSequence([seed, scan, 0x9D1]).generate_state(3)
    return "".join(f"{int(w):08x}" for w in words)


def image_path(root, pid: str, view: int) -> Path:
    return Path(root, pid, "blended_images", f"{view:08d}.jpg")


def masked_image_path(root, pid: str, view: int) -> Path:
    return Path(root, pid, "blended_images", f"{view:08d}_masked.jpg")


def cam_path(root, pid: str, view: int) -> Path:
    return Path(root, pid, "cams", f"{view:08d}_cam.txt")


def pair_path(root, pid: str) -> Path:
    return Path(root, pid, "cams", "pair.txt")


def depth_path(root, pid: str, view: int) -> Path:
    return Path(root, pid, "rendered_depth_maps", f"{view:08d}.pfm")


def list_path(root, name: str) -> Path:
    return Path(root, name)


def _sparse_points(rig, depths: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """N x 3 world points (mm): a seeded subset of every view's surface pixels, back-projected."""
    K_inv = np.linalg.inv(rig.K)
    out = []
    for T, depth in zip(rig.cam_T_world, depths, strict=True):
        ys, xs = np.nonzero(depth > 0)
        if xs.size == 0:
            continue
        pick = rng.choice(xs.size, size=min(POINTS_PER_VIEW, xs.size), replace=False)
        z = depth[ys[pick], xs[pick]].astype(np.float64)
        pix = np.stack([xs[pick], ys[pick], np.ones(pick.size)], axis=1).astype(np.float64)
        cam = (pix @ K_inv.T) * z[:, None]
        out.append((cam - T[:3, 3]) @ T[:3, :3])  # R^T (X_cam - t)
    return np.concatenate(out) if out else np.zeros((0, 3))


def _pairs(rig, depths: np.ndarray, rng: np.random.Generator) -> ViewPairs:
    w, h = rig.size
    pts = _sparse_points(rig, depths, rng)
    visible = np.stack([project_visibility(pts, rig.K, T, w, h, depth=depths[v], rel_tol=0.005)
                        for v, T in enumerate(rig.cam_T_world)])
    best = select_views(view_selection_scores(rig.centers, pts, visible), NUM_SOURCES)
    # Sources that share no point with the reference are dropped, so a view may list fewer than 10.
    sources, scores = [], []
    for src, sc in zip(best.sources, best.scores, strict=True):
        keep = [k for k, s in enumerate(sc) if s > 0]
        sources.append([src[k] for k in keep])
        scores.append([sc[k] for k in keep])
    return ViewPairs(refs=best.refs, sources=sources, scores=scores)


def _masked(image: np.ndarray, depth: np.ndarray) -> np.ndarray:
    return np.where((depth > 0)[:, :, None], image, 0).astype(np.uint8)


def write_blendedmvs_scan(out_root: str | os.PathLike, scan: int, *, size: tuple[int, int] = DEFAULT_SIZE,
                          num_views: int = 49, seed: int = 0, profile: str = "default",
                          workers: int = 2) -> BlendedMVSScanSummary:
    """Render scan ``scan`` and write it as ``{out_root}/{PID}/`` (the lists: :func:`write_blendedmvs_set`).

    Args:
        out_root: output root (created).
        scan: the scan number N (positive); it seeds the scene, rig, units and noise.
        size: (W, H) of the images, multiples of 4 (BlendedMVS low-res: 768x576).
        num_views: 2..49 views of the scan's rig.
        seed: global seed.
        profile: ``default`` or ``hard`` scenes.
        workers: threads rendering views in parallel (the output does not depend on it).
    """
    start = time.perf_counter()
    if scan < 1:
        raise MochaInputError(f"scan numbers start at 1, got {scan}")
    root = os.fspath(out_root)
    rig = dataset_rig(size, num_views, _seed(seed, scan, 0x516))
    w, h = rig.size
    scene_seed = _seed(seed, scan, 0x5CE)
    scene = make_scene(scene_seed, profile)
    renderer = Renderer(scene, seed=scene_seed)
    lo_u, hi_u = np.log(UNIT_RANGE[0]), np.log(UNIT_RANGE[1])
    unit = float(np.exp(np.random.default_rng([seed, scan, 0x0417]).uniform(lo_u, hi_u)))
    pid = scan_pid(seed, scan)
    depths = np.zeros((len(rig), h, w), dtype=np.float32)
    ranges = np.zeros((len(rig), 2))

    def one_view(v: int) -> None:
        images, depth = renderer.render(rig.K, rig.cam_T_world[v], w, h, (LIGHTS[TEST_LIGHT],),
                                        np.random.default_rng([seed, scan, v]))
        depths[v] = depth
        write_image(image_path(root, pid, v), images[0])
        write_image(masked_image_path(root, pid, v), _masked(images[0], depth))
        write_pfm(depth_path(root, pid, v), (depth.astype(np.float64) * unit).astype(np.float32))

    # Views are independent (own noise stream, own files): threads give the same bytes in any order.
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one_view, range(len(rig))))
    for v in range(len(rig)):
        valid = depths[v][depths[v] > 0].astype(np.float64) * unit
        if valid.size == 0:
            raise MochaInputError(f"scan {scan}: view {v} sees no surface")
        lo, hi = np.percentile(valid, RANGE_PERCENTILES)
        # A view of one flat depth (never seen on these rigs) still needs DEPTH_MAX > DEPTH_MIN.
        ranges[v] = lo, max(hi, lo * 1.01)
        T = rig.cam_T_world[v].copy()
        T[:3, 3] *= unit
        write_cam(cam_path(root, pid, v), CamFile(
            K=rig.K, cam_T_world=T, depth_line=DepthLine.MIN_INTERVAL_NUM_MAX, depth_min=float(ranges[v, 0]),
            depth_interval=float((ranges[v, 1] - ranges[v, 0]) / MVSNET_CAM_NUM_PLANES),
            depth_num=MVSNET_CAM_NUM_PLANES, depth_max=float(ranges[v, 1])))
    write_pair(pair_path(root, pid), _pairs(rig, depths, np.random.default_rng([seed, scan, 0xA1B])))
    return BlendedMVSScanSummary(scan=scan, pid=pid, size=(w, h), num_views=len(rig), unit=unit,
                                 depth_range=(float(ranges[:, 0].min()), float(ranges[:, 1].max())),
                                 objects=[ob.name for ob in scene.objects], seconds=time.perf_counter() - start)


def _write_list(path: Path, pids: list[str]) -> None:
    atomic_write_bytes(path, "".join(f"{p}\r\n" for p in pids).encode("ascii"))


def write_blendedmvs_set(out_root: str | os.PathLike, num_scans: int, *, size: tuple[int, int] = DEFAULT_SIZE,
                         num_views: int = 49, seed: int = 0, profile: str = "default", workers: int = 2,
                         on_scan=None) -> list[BlendedMVSScanSummary]:
    """Scans 1..num_scans and the three lists (options as :func:`write_blendedmvs_scan`).

    ``on_scan``: called with each scan's summary as soon as it is written (the CLI prints it). The
    lists are written last, so a root whose lists exist holds every scan they name.
    """
    if num_scans < 1:
        raise MochaInputError(f"--scans must be at least 1, got {num_scans}")
    out = []
    for scan in range(1, num_scans + 1):
        s = write_blendedmvs_scan(out_root, scan, size=size, num_views=num_views, seed=seed, profile=profile,
                                  workers=workers)
        out.append(s)
        if on_scan is not None:
            on_scan(s)
    pids = [s.pid for s in out]
    n_val = max(1, round(num_scans * VALIDATION_SHARE)) if num_scans > 1 else 1
    train, val = (pids[:-n_val], pids[-n_val:]) if num_scans > 1 else (pids, pids)
    for name, listed in zip(LIST_NAMES, (train, val, pids), strict=True):
        _write_list(list_path(out_root, name), listed)
    return out
