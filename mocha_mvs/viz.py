"""Colour maps and the one-page summary figure of ``mocha demo`` (OpenCV and numpy only).

The colour map itself is ``mocha_mvs.commands.stereo.disparity_to_colour`` (turbo, non-finite black),
reused here for depth and error maps so every preview of the project looks the same.
"""

from __future__ import annotations

import numpy as np

__all__ = ["colourise", "error_to_colour", "labelled", "summary_figure"]


def colourise(values: np.ndarray, vmin: float, vmax: float, valid: np.ndarray | None = None) -> np.ndarray:
    """``H x W`` floats -> ``H x W x 3`` uint8 RGB over ``[vmin, vmax]``; pixels outside ``valid`` black."""
    from mocha_mvs.commands.stereo import disparity_to_colour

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
