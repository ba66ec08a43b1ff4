"""A slow, obviously correct numpy (float64) version of the fusion, used only by the tests.

It follows ``mocha_mvs.fusion.consistency`` (semantics in its module docstring) and the mode
rules of ``mocha_mvs.fusion.config`` literally: one pixel and one source at a time, explicit
bilinear interpolation with zeros outside, and every consistency level compared as written
(``dist < i / (4 * 10^t)``), with IGEV-MVS's bisection re-running the whole check for each trial t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mocha_core.geometry import MIN_VISIBLE_DEPTH
from mocha_mvs.fusion.config import FusionConfig, levels_for

__all__ = ["RefView", "bilinear_zero", "pair_errors", "all_pair_errors", "view_result", "fuse_reference"]


@dataclass
class RefView:
    """One view's inputs: depth H x W, confidence H x W or None, K 3 x 3, cam_T_world 4 x 4, rgb H x W x 3."""

    depth: np.ndarray
    confidence: np.ndarray | None
    K: np.ndarray
    cam_T_world: np.ndarray
    rgb: np.ndarray


def bilinear_zero(image: np.ndarray, x: float, y: float) -> float:
    """Bilinear sample at (x, y) = (column, row), pixel centres at integers, zero outside the image."""
    h, w = image.shape
    x0, y0 = math.floor(x), math.floor(y)
    value = 0.0
    for yy, wy in ((y0, 1.0 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1.0 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= xx < w and 0 <= yy < h:
                value += wx * wy * float(image[yy, xx])
    return value


def pair_errors(ref: RefView, src: RefView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per reference pixel: (dist, rel, reprojected depth) against one source; dist = rel = inf where undefined."""
    h, w = ref.depth.shape
    src_T_ref = src.cam_T_world @ np.linalg.inv(ref.cam_T_world)
    ref_T_src = np.linalg.inv(src_T_ref)
    K_ref_inv, K_src_inv = np.linalg.inv(ref.K), np.linalg.inv(src.K)
    dist = np.full((h, w), np.inf)
    rel = np.full((h, w), np.inf)
    depth = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            d = float(ref.depth[y, x])
            if d <= 0:
                continue
            X_ref = d * (K_ref_inv @ np.array([x, y, 1.0]))
            X_src = src_T_ref[:3, :3] @ X_ref + src_T_ref[:3, 3]
            if X_src[2] <= MIN_VISIBLE_DEPTH:
                continue
            u, v, _ = (src.K @ X_src) / X_src[2]
            d_src = bilinear_zero(src.depth, u, v)
            if d_src <= 0:
                continue
            X_back = d_src * (K_src_inv @ np.array([u, v, 1.0]))
            X_ref2 = ref_T_src[:3, :3] @ X_back + ref_T_src[:3, 3]
            if X_ref2[2] <= MIN_VISIBLE_DEPTH:
                continue
            u2, v2, _ = (ref.K @ X_ref2) / X_ref2[2]
            dist[y, x] = math.hypot(u2 - x, v2 - y)
            rel[y, x] = abs(X_ref2[2] - d) / d
            depth[y, x] = X_ref2[2]
    return dist, rel, depth


def view_result(ref: RefView, errors: list, levels, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask, averaged depth) of one reference view from its per-source errors at the given levels."""
    passed = np.zeros(ref.depth.shape, dtype=bool)
    consistent_sets = []
    for level in levels:
        consistent = [(dist < level.pixel) & (rel < level.rel) for dist, rel, _ in errors]
        passed |= np.sum(consistent, axis=0) >= level.min_views
        consistent_sets.append(consistent)
    last = consistent_sets[-1]
    depth_sum = ref.depth.astype(np.float64) + sum(np.where(c, e[2], 0.0) for c, e in zip(last, errors))
    count = 1 + np.sum(last, axis=0)
    return passed & keep & (ref.depth > 0), depth_sum / count


def all_pair_errors(views: dict, pairs: list[tuple[int, list[int]]]) -> dict:
    """{(ref, src): pair_errors} for every listed pair (the slow part; reusable across configurations)."""
    return {(r, s): pair_errors(views[r], views[s]) for r, srcs in pairs for s in srcs}


def fuse_reference(views: dict, pairs: list[tuple[int, list[int]]], config: FusionConfig,
                   errors: dict | None = None) -> dict:
    """Fuse a scan; returns {"masks": {ref: H x W bool}, "depth": {ref: H x W}, "xyz": {ref: M x 3},
    "rgb": {ref: M x 3}, "t": the t used (None for normal)}.

    ``views`` maps a view id to a :class:`RefView`; ``pairs`` lists (ref, ranked sources); ``errors``
    optionally holds :func:`all_pair_errors` of these pairs.
    """
    pairs = [(r, s[: config.num_src] if config.num_src else s) for r, s in pairs]
    if errors is None:
        errors = all_pair_errors(views, pairs)
    errors = {r: [errors[(r, s)] for s in srcs] for r, srcs in pairs}
    keep = {}
    for r, _ in pairs:
        v = views[r]
        if config.uses_confidence and v.confidence is not None:
            keep[r] = v.confidence > config.conf_thresh
        else:
            keep[r] = np.ones(v.depth.shape, dtype=bool)
    t = None
    if config.mode == "igev":
        lo, hi = config.igev_range
        for _ in range(config.igev_steps):
            t = (lo + hi) / 2
            fractions = [np.mean(view_result(views[r], errors[r], levels_for(config, t), keep[r])[0]) for r, _ in pairs]
            if np.mean(fractions) >= config.igev_target:
                lo = t
            else:
                hi = t
    elif config.mode == "dynamic":
        t = config.dynamic_t
    out = {"masks": {}, "depth": {}, "xyz": {}, "rgb": {}, "t": t}
    for r, _ in pairs:
        v = views[r]
        mask, depth = view_result(v, errors[r], levels_for(config, t), keep[r])
        ys, xs = np.nonzero(mask)
        d = depth[ys, xs]
        X_cam = (np.linalg.inv(v.K) @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)) * d
        world_T_cam = np.linalg.inv(v.cam_T_world)
        X_world = world_T_cam[:3, :3] @ X_cam + world_T_cam[:3, 3:]
        out["masks"][r], out["depth"][r] = mask, depth
        out["xyz"][r], out["rgb"][r] = X_world.T, v.rgb[ys, xs]
    return out
