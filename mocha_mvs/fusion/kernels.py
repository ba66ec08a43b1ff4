"""Compiled CPU kernels of the fusion (numba, an optional dependency: ``pip install -e '.[fast]'``).

Per reference row and source, one pass over the row does what :mod:`mocha_mvs.fusion.consistency`
does in ~20 tensor passes: the round trip (composed 3 x 4 matrices, bilinear sampling with zeros
outside, the undefined cases) and the errors, into row arrays that stay in cache; the mode's rule and
the depth average follow per pixel. A second kernel writes the surviving pixels' world points and
colours straight into the PLY vertex buffer. Rows run in parallel (``prange``), each row's pixels in
order, so the points come out row-major, as in the torch path.

Why three loops per row and source, not one loop per pixel over the sources: LLVM vectorises the
projection and the error loops (4 doubles per AVX2 instruction) but not a loop containing the
bilinear gather, so the gather runs alone in its own loop, and only loads there: the four corners go
to row arrays, and their weights, the backward half, the errors and the mode's rule are one
vectorised loop (:func:`_fold_row`). On the 2-core CI machine the split into passes was 2.2x faster
than the one-loop kernel (which was no faster than the torch path), and taking the weights and the
rule out of the gather loop another 1.35x (bench/fusion_speed.py, docs/BENCHMARKS.md). Dynamic mode's
nine per-level counts are 7-bit fields of one uint64 per pixel, so that one shifted add counts a
source at every level it passes, instead of nine passes over the row.

Semantics are those of ``consistency.py`` (its module docstring) and ``reference.py``, computed in the
working dtype of the matrices, as the torch path's ``dtype``: float32 by default (8 lanes per AVX2
instruction instead of 4: 1.6x faster on the checks), float64 for the tests that hold the kernels to
the float64 reference (identical masks). The depth maps stay float32 in either case. The matrices are composed in pixel
coordinates (no ``grid_sample`` normalisation): ``fwd`` maps ``d (x, y, 1)`` of the reference to
``z (u, v, 1)`` of the source, ``back`` maps ``d_s (u, v, 1)`` back to ``z' (x', y', 1)``.

This module imports numba at the top; :mod:`mocha_mvs.fusion.cpu_path` imports it only when the numba
backend is used. ``cache=True`` keeps the compiled code on disk beside this file (or in numba's user
cache), so only the first run after an install pays the compilation, once per working dtype: ~23 s
on the 2-core machine (``mocha demo``'s fuse stage took 24.9 s in a fresh clone, ~1-2 s once cached),
then 0.6-0.8 s to load it per process, which :mod:`~mocha_mvs.fusion.cpu_path` overlaps with reading.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange

from mocha_core.geometry import MIN_VISIBLE_DEPTH

__all__ = ["MODE_NORMAL", "MODE_DYNAMIC", "MODE_STRICTNESS", "check_reference", "workspace", "emit_points"]

MODE_NORMAL = 0  # one level: dist < pixel and rel < rel_thresh in >= min_views sources
MODE_DYNAMIC = 1  # levels i = lo..hi: max(a dist, b rel) < i in >= i sources
MODE_STRICTNESS = 2  # igev's first pass: q = min_i e_(i) / i per pixel (consistency.dynamic_strictness)

_MIN_Z = MIN_VISIBLE_DEPTH


@numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"contract"})
def _project_row(row, y, xs, fwd, s, width, height, pitch, u_out, v_out, corner, ok_out):
    """Forward half of the round trip for one row of reference pixels and source ``s`` (vectorised by LLVM).

    Writes per pixel the source position (u, v), the flat index of its top-left bilinear corner in the
    zero-padded source map (pitch = width + 2), and whether the sample can be defined: depth > 0, in
    front of the source camera, and (u, v) within one pixel of the image (else all four corners read 0).
    ``xs`` holds the column numbers in the working dtype T (float32 or float64, that of ``fwd``, ``u_out``
    and ``v_out``); every constant is a T, since a float64 literal would promote float32 arithmetic.
    """
    T = xs.dtype.type
    f00, f01, f02, f03 = fwd[s, 0, 0], fwd[s, 0, 1], fwd[s, 0, 2], fwd[s, 0, 3]
    f10, f11, f12, f13 = fwd[s, 1, 0], fwd[s, 1, 1], fwd[s, 1, 2], fwd[s, 1, 3]
    f20, f21, f22, f23 = fwd[s, 2, 0], fwd[s, 2, 1], fwd[s, 2, 2], fwd[s, 2, 3]
    w_f, h_f, y_f = T(width), T(height), T(y)
    zero, one, min_z, outside = T(0.0), T(1.0), T(_MIN_Z), T(-0.5)
    for x in range(width):
        d = T(row[x])
        dx = d * xs[x]
        dy = d * y_f
        hz = f20 * dx + f21 * dy + f22 * d + f23
        inv = one / hz
        u = (f00 * dx + f01 * dy + f02 * d + f03) * inv
        v = (f10 * dx + f11 * dy + f12 * d + f13) * inv
        ok = (d > zero) & (hz > min_z) & (u > -one) & (u < w_f) & (v > -one) & (v < h_f)
        # Undefined samples read the map's corner (index 0, inside it) and are zeroed after the gather.
        u = u if ok else outside
        v = v if ok else outside
        u_out[x] = u
        v_out[x] = v
        # In int32 (exact at any size, unlike a float32 product): floor(u), floor(v) >= -1 here.
        corner[x] = np.int32((np.int32(np.floor(v)) + 1) * pitch + np.int32(np.floor(u)) + 1)
        ok_out[x] = ok


@numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)
def _gather_row(src, pitch, corner, width, taps):
    """The four bilinear corners of every pixel of the row, loads only: ``taps[k, x]``, k = 00, 01, 10, 11.

    The one loop LLVM cannot vectorise (AVX2 gathers are slower than scalar loads on this CPU), so it
    does nothing else: no branch, no arithmetic but the index. The unsigned index spares numba's
    negative-index wraparound code.
    """
    for x in range(width):
        i = np.uint32(corner[x])
        taps[0, x] = src[i]
        taps[1, x] = src[i + np.uint32(1)]
        taps[2, x] = src[i + np.uint32(pitch)]
        taps[3, x] = src[i + np.uint32(pitch + 1)]


@numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)
def _bilinear(u, v, one, t00, t01, t10, t11):
    """``reference.bilinear_zero``'s weights and order of terms (inlined where it is called, whose
    ``contract`` may fuse its products into FMAs: a last-bit difference). All arguments are of one dtype."""
    fx = u - np.floor(u)
    fy = v - np.floor(v)
    return ((one - fx) * (one - fy)) * t00 + (fx * (one - fy)) * t01 + ((one - fx) * fy) * t10 + (fx * fy) * t11


@numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"contract"})
def _round_trip(d, x_f, y_f, u, v, sampled, t00, t01, t10, t11, b00, b01, b02, b03, b10, b11, b12, b13, b20, b21,
                b22, b23, zero, one, min_z):
    """Backward half for one pixel: (ok, dist, rel, z'); dist and rel are only meaningful where ok.

    Every argument but ``sampled`` has the working dtype (``zero``, ``one``, ``min_z``: its constants),
    and so have the results."""
    ds = _bilinear(u, v, one, t00, t01, t10, t11)
    ds = ds if sampled else zero
    su = ds * u
    sv = ds * v
    z2 = b20 * su + b21 * sv + b22 * ds + b23
    ok = (ds > zero) & (z2 > min_z)
    inv2 = one / (z2 if ok else one)
    ex = (b00 * su + b01 * sv + b02 * ds + b03) * inv2 - x_f
    ey = (b10 * su + b11 * sv + b12 * ds + b13) * inv2 - y_f
    dist = np.sqrt(ex * ex + ey * ey)
    rel = np.abs(z2 - d) / (d if d > zero else one)
    return ok, dist, rel, z2


@numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"contract"})
def _errors_row(row, y, xs, back, s, u_in, v_in, sampled, taps, width, dist_out, rel_out, z2_out, ok_out):
    """Backward half for one row and source ``s`` into row arrays: dist, rel and z' where ok (for tests;
    the check kernel folds the same :func:`_round_trip` straight into the per-pixel state)."""
    T = xs.dtype.type
    b00, b01, b02, b03 = back[s, 0, 0], back[s, 0, 1], back[s, 0, 2], back[s, 0, 3]
    b10, b11, b12, b13 = back[s, 1, 0], back[s, 1, 1], back[s, 1, 2], back[s, 1, 3]
    b20, b21, b22, b23 = back[s, 2, 0], back[s, 2, 1], back[s, 2, 2], back[s, 2, 3]
    y_f, zero, one, min_z = T(y), T(0.0), T(1.0), T(_MIN_Z)
    for x in range(width):
        ok, dist, rel, z2 = _round_trip(T(row[x]), xs[x], y_f, u_in[x], v_in[x], sampled[x], T(taps[0, x]),
                                        T(taps[1, x]), T(taps[2, x]), T(taps[3, x]), b00, b01, b02, b03, b10, b11,
                                        b12, b13, b20, b21, b22, b23, zero, one, min_z)
        dist_out[x] = dist
        rel_out[x] = rel
        z2_out[x] = z2
        ok_out[x] = ok


@numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath={"contract"})
def _fold_row(row, y, xs, back, s, u_in, v_in, sampled, taps, width, mode, pixel, rel_thresh, scale_px, scale_rel,
              level_lo, n_levels, count, total, packed, scores):
    """Backward half for one row and source ``s``, folded into the pixels' state by the mode's rule.

    normal: ``count``/``total`` gain the source where dist < pixel and rel < rel_thresh.
    dynamic: with the score e = max(scale_px dist, scale_rel rel), 7-bit field k of ``packed`` counts
    the sources with e < level_lo + k (one shifted add for all levels: the source is in field k iff
    k >= b, b = #levels <= e = clamp(floor(e) - level_lo + 1), exact since the levels are integers);
    ``count``/``total`` gain it at the loosest level. strictness: ``scores[s]`` = e (inf where undefined).
    The thresholds are taken in the working dtype (that of ``xs``), and ``total`` sums in it too: with a
    float64 sum, LLVM vectorises float32 checks 4 lanes wide instead of 8. ``scores`` are float64.
    """
    T = xs.dtype.type
    b00, b01, b02, b03 = back[s, 0, 0], back[s, 0, 1], back[s, 0, 2], back[s, 0, 3]
    b10, b11, b12, b13 = back[s, 1, 0], back[s, 1, 1], back[s, 1, 2], back[s, 1, 3]
    b20, b21, b22, b23 = back[s, 2, 0], back[s, 2, 1], back[s, 2, 2], back[s, 2, 3]
    y_f, zero, one, min_z = T(y), T(0.0), T(1.0), T(_MIN_Z)
    if mode == MODE_NORMAL:
        pixel_t, rel_t = T(pixel), T(rel_thresh)
        for x in range(width):
            ok, dist, rel, z2 = _round_trip(T(row[x]), xs[x], y_f, u_in[x], v_in[x], sampled[x], T(taps[0, x]),
                                            T(taps[1, x]), T(taps[2, x]), T(taps[3, x]), b00, b01, b02, b03, b10,
                                            b11, b12, b13, b20, b21, b22, b23, zero, one, min_z)
            c = ok & (dist < pixel_t) & (rel < rel_t)
            count[y, x] += np.int32(c)
            total[y, x] += z2 if c else zero
        return
    scale_px_t, scale_rel_t, inf = T(scale_px), T(scale_rel), T(np.inf)
    if mode == MODE_STRICTNESS:
        for x in range(width):
            ok, dist, rel, z2 = _round_trip(T(row[x]), xs[x], y_f, u_in[x], v_in[x], sampled[x], T(taps[0, x]),
                                            T(taps[1, x]), T(taps[2, x]), T(taps[3, x]), b00, b01, b02, b03, b10,
                                            b11, b12, b13, b20, b21, b22, b23, zero, one, min_z)
            scores[s, y, x] = max(dist * scale_px_t, rel * scale_rel_t) if ok else inf
        return
    hi, lo_f, n_f = T(level_lo + n_levels - 1), T(level_lo), T(n_levels)
    ones = _field_ones(n_levels)
    for x in range(width):
        ok, dist, rel, z2 = _round_trip(T(row[x]), xs[x], y_f, u_in[x], v_in[x], sampled[x], T(taps[0, x]),
                                        T(taps[1, x]), T(taps[2, x]), T(taps[3, x]), b00, b01, b02, b03, b10, b11,
                                        b12, b13, b20, b21, b22, b23, zero, one, min_z)
        e = max(dist * scale_px_t, rel * scale_rel_t) if ok else inf
        b = min(max(np.floor(e) - lo_f + one, zero), n_f)
        shift = np.uint64(_FIELD_BITS) * np.uint64(np.int32(b))
        packed[y, x] += (ones << shift) & ones
        c = e < hi
        count[y, x] += np.int32(c)
        total[y, x] += z2 if c else zero


_FIELD_BITS = 7  # per level in the packed counts: 9 levels in a uint64, counts up to 127


@numba.njit(cache=True, nogil=True)
def _field_ones(n_levels):
    """A uint64 with a 1 at the low bit of each of the ``n_levels`` fields."""
    ones = np.uint64(0)
    for k in range(n_levels):
        ones |= np.uint64(1) << np.uint64(_FIELD_BITS * k)
    return ones


@numba.njit(cache=True, nogil=True)
def _field(packed, k):
    return np.int64((packed >> np.uint64(_FIELD_BITS * k)) & np.uint64((1 << _FIELD_BITS) - 1))


@numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy", boundscheck=False)
def check_reference(depth, ref_slot, keep, use_keep, slots, fwd, back, mode, pixel, rel, min_views, scale_px,
                    scale_rel, level_lo, level_hi, out_pass, out_value, row_counts, work, threads):
    """Check every pixel of one reference view against its sources.

    The rows are split into one block per thread. Each thread runs source after source over its block,
    each row through :func:`_project_row`, :func:`_gather_row` and :func:`_fold_row` (one pass over
    the row per (reference, source) pair), and the mode's rule follows per pixel. Source-major order
    keeps one source map's neighbourhood in cache while the block's rows walk over it (1.4x faster than
    all sources per row, bench/fusion_speed.py).

    Args:
        depth: V x (H + 2) x (W + 2) float32 pool of depth maps with a zero border (0 = invalid); the
            reference is ``depth[ref_slot]``.
        keep: H x W bool, pixels to check (the confidence filter) where ``use_keep``.
        slots: S int64 pool slots of the ranked sources.
        fwd, back: S x 3 x 4 (module docstring), float32 or float64: the dtype the checks compute in.
        mode: MODE_NORMAL (``pixel``, ``rel``, ``min_views``), MODE_DYNAMIC (``scale_px``,
            ``scale_rel``, levels ``level_lo..level_hi``, at most 9) or MODE_STRICTNESS (same levels,
            base scales).
        out_pass: H x W uint8, set to 1 where the pixel passes (normal, dynamic) or was checked (strictness).
        out_value: H x W float64, the averaged depth where it passes, or q (inf: cannot pass).
        row_counts: H int64, per row the number of pixels set in ``out_pass``.
        work: :func:`workspace` arrays for this size and source count.
        threads: row blocks, one per thread (``numba.get_num_threads()``, passed in: reading it here
            would stop numba caching the compiled kernel).

    Returns:
        (pixels with depth, pixels checked).
    """
    masked, count, total, packed, scores = work
    height, width = depth.shape[1] - 2, depth.shape[2] - 2
    pitch = width + 2
    n_src = slots.shape[0]
    n_levels = level_hi - level_lo + 1
    if mode != MODE_NORMAL and n_levels * _FIELD_BITS > 64:
        raise ValueError("at most 9 dynamic levels fit the packed counts")
    # A field holds 127: every 64 sources, counts above level_hi (which no test needs) are clipped.
    clip_every = 64
    flat = depth.reshape(depth.shape[0], -1)
    xs = np.arange(width).astype(fwd.dtype)
    valid_rows = np.zeros(height, dtype=np.int64)
    checked_rows = np.zeros(height, dtype=np.int64)
    for t in prange(threads):
        y_lo, y_hi = t * height // threads, (t + 1) * height // threads
        u = np.empty(width, dtype=fwd.dtype)
        v = np.empty(width, dtype=fwd.dtype)
        corner = np.empty(width, dtype=np.int32)
        sampled = np.empty(width, dtype=np.bool_)
        taps = np.empty((4, width), dtype=np.float32)
        ranked = np.empty(n_src)
        for y in range(y_lo, y_hi):
            n_valid = 0
            n_checked = 0
            for x in range(width):
                d = depth[ref_slot, y + 1, x + 1]
                n_valid += d > 0
                # Pixels not to check get depth 0, which no round trip defines.
                if use_keep and not keep[y, x]:
                    d = np.float32(0.0)
                n_checked += d > 0
                masked[y, x] = d
                count[y, x] = 0
                total[y, x] = 0.0
                packed[y, x] = 0
            valid_rows[y] = n_valid
            checked_rows[y] = n_checked
        for s in range(n_src):
            src = flat[slots[s]]
            for y in range(y_lo, y_hi):
                row = masked[y]
                _project_row(row, y, xs, fwd, s, width, height, pitch, u, v, corner, sampled)
                _gather_row(src, pitch, corner, width, taps)
                _fold_row(row, y, xs, back, s, u, v, sampled, taps, width, mode, pixel, rel, scale_px, scale_rel,
                          level_lo, n_levels, count, total, packed, scores)
                if mode == MODE_DYNAMIC and (s + 1) % clip_every == 0:
                    for x in range(width):
                        clipped = np.uint64(0)
                        for k in range(n_levels):
                            clipped |= np.uint64(min(_field(packed[y, x], k), level_hi)) << np.uint64(_FIELD_BITS * k)
                        packed[y, x] = clipped
        for y in range(y_lo, y_hi):
            n_out = 0
            for x in range(width):
                out_pass[y, x] = 0
                d = np.float64(masked[y, x])
                if not d > 0:
                    continue
                if mode == MODE_STRICTNESS:
                    q = np.inf
                    # q = min_i (i-th smallest score) / i: insertion sort of <= ~10 scores.
                    for s in range(n_src):
                        key = scores[s, y, x]
                        j = s - 1
                        while j >= 0 and ranked[j] > key:
                            ranked[j + 1] = ranked[j]
                            j -= 1
                        ranked[j + 1] = key
                    for i in range(level_lo, min(level_hi, n_src) + 1):
                        q = min(q, ranked[i - 1] / i)
                    out_pass[y, x] = 1
                    out_value[y, x] = q
                    n_out += 1
                    continue
                if mode == MODE_NORMAL:
                    passed = count[y, x] >= min_views
                else:
                    # Level i passes with at least i sources consistent at it.
                    passed = False
                    for k in range(n_levels):
                        if _field(packed[y, x], k) >= level_lo + k:
                            passed = True
                if passed:
                    out_pass[y, x] = 1
                    out_value[y, x] = (d + total[y, x]) / (1 + count[y, x])
                    n_out += 1
            row_counts[y] = n_out
    return valid_rows.sum(), checked_rows.sum()


def workspace(height: int, width: int, n_src: int, strictness: bool, dtype=np.float64) -> tuple:
    """The per-pixel state of :func:`check_reference`, allocated once per scan and reused per view.

    (masked reference depth H x W float32, consistent count H x W int32, depth sum H x W ``dtype`` (the
    working dtype), packed per-level counts H x W uint64, all scores S x H x W float64 (strictness
    only, else 1 x 1 x 1)).
    """
    scores = np.empty((n_src, height, width) if strictness else (1, 1, 1))
    return (np.empty((height, width), dtype=np.float32), np.empty((height, width), dtype=np.int32),
            np.empty((height, width), dtype=dtype), np.empty((height, width), dtype=np.uint64), scores)


@numba.njit(cache=True, nogil=True, parallel=True)
def emit_points(out_pass, out_depth, row_counts, K_inv, world_T_cam, image, xyz, rgb, pixels, keep_pixels):
    """Write the passing pixels of one view as world points, row-major, from index 0 on.

    Args:
        out_pass, out_depth, row_counts: from :func:`check_reference`.
        K_inv: 3 x 3 float64; world_T_cam: 4 x 4 float64.
        image: H x W x 3 uint8 colours of the view.
        xyz: M x 3 float32 and rgb: M x 3 uint8 (views of the PLY vertex buffer); pixels: M int32.

    Returns:
        the number of points written.
    """
    height, width = out_pass.shape
    offsets = np.empty(height + 1, dtype=np.int64)
    offsets[0] = 0
    for y in range(height):
        offsets[y + 1] = offsets[y] + row_counts[y]
    for y in prange(height):
        k = offsets[y]
        for x in range(width):
            if out_pass[y, x] == 0:
                continue
            d = out_depth[y, x]
            cx = d * (K_inv[0, 0] * x + K_inv[0, 1] * y + K_inv[0, 2])
            cy = d * (K_inv[1, 0] * x + K_inv[1, 1] * y + K_inv[1, 2])
            cz = d * (K_inv[2, 0] * x + K_inv[2, 1] * y + K_inv[2, 2])
            for c in range(3):
                xyz[k, c] = np.float32(world_T_cam[c, 0] * cx + world_T_cam[c, 1] * cy + world_T_cam[c, 2] * cz
                                       + world_T_cam[c, 3])
                rgb[k, c] = image[y, x, c]
            if keep_pixels:
                pixels[k] = y * width + x
            k += 1
    return offsets[height]
