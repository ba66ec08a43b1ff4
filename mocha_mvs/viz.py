"""Colour maps and the one-page summary figure of ``mocha demo`` (OpenCV and numpy only).

One colour map, :func:`disparity_to_colour` (turbo, non-finite black), serves disparity, depth,
confidence and error maps, so every preview of the project looks the same.

>>> disparity_to_colour(np.array([[0.0, 1.0, np.nan]])).shape
(1, 3, 3)
>>> disparity_to_colour(np.array([[0.0, 1.0, np.nan]]))[0, 2].tolist()
[0, 0, 0]
"""

from __future__ import annotations

import numpy as np

__all__ = ["disparity_to_colour", "colourise", "error_to_colour", "labelled", "summary_figure"]


def disparity_to_colour(disp, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """``H x W`` float disparity -> ``H x W x 3`` uint8 RGB (turbo colour map; non-finite pixels black).

    The range is ``[vmin, vmax]``, by default the finite values' minimum and maximum.
    """
    import cv2

    d = np.asarray(disp, dtype=np.float64)
    finite = np.isfinite(d)
    if not finite.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.min(d[finite])) if vmin is None else vmin
    hi = float(np.max(d[finite])) if vmax is None else vmax
    scaled = np.zeros_like(d) if hi <= lo else (np.where(finite, d, lo) - lo) / (hi - lo)
    u8 = np.clip(np.round(scaled * 255.0), 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~finite] = 0
    return rgb


def colourise(values: np.ndarray, vmin: float, vmax: float, valid: np.ndarray | None = None) -> np.ndarray:
    """``H x W`` floats -> ``H x W x 3`` uint8 RGB over ``[vmin, vmax]``; pixels outside ``valid`` black."""
    v = np.asarray(values, dtype=np.float64)
    if valid is not None:
        v = np.where(valid, v, np.nan)
    return disparity_to_colour(v, vmin, vmax)


def error_to_colour(error: np.ndarray, valid: np.ndarray, vmax: float) -> np.ndarray:
    """``H x W`` absolute errors -> RGB, 0 (blue) .. ``vmax`` and above (red); invalid pixels black."""
    return colourise(np.minimum(error, vmax), 0.0, vmax, valid)


def labelled(image: np.ndarray, title: str, scale: int = 1) -> np.ndarray:
    """An RGB panel upscaled by ``scale`` (nearest, so pixels stay visible) with a title bar above it."""
    import cv2

    img = np.ascontiguousarray(image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, 2))
    if scale != 1:
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    bar = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img.astype(np.uint8)], axis=0)


def summary_figure(panels: list[tuple[str, np.ndarray]], columns: int = 2, scale: int = 2,
                   footer: str = "") -> np.ndarray:
    """Titled RGB panels of one size in a grid (row-major), with an optional footer line; uint8 RGB."""
    import cv2

    tiles = [labelled(img, title, scale) for title, img in panels]
    h, w = tiles[0].shape[:2]
    blank = np.full((h, w, 3), 255, np.uint8)
    tiles += [blank] * (-len(tiles) % columns)
    pad = 6
    rows = []
    for r in range(0, len(tiles), columns):
        row = []
        for t in tiles[r:r + columns]:
            row += [t, np.full((h, pad, 3), 255, np.uint8)]
        rows.append(np.concatenate(row[:-1], axis=1))
    grid = np.concatenate([np.concatenate([row, np.full((pad, row.shape[1], 3), 255, np.uint8)], 0)
                           for row in rows], axis=0)
    if footer:
        lines = footer.split("\n")
        bar = np.full((18 * len(lines) + 6, grid.shape[1], 3), 255, np.uint8)
        for i, line in enumerate(lines):
            cv2.putText(bar, line, (4, 16 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        grid = np.concatenate([grid, bar], axis=0)
    return grid
