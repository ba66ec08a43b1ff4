"""Image-space disparity metrics with validity masks: EPE, bad-N, and KITTI's D1.

* ``epe``: mean absolute disparity error over valid pixels (px).
* ``bad_N``: percentage of valid pixels with error > N px.
* ``d1``: KITTI 2015 outlier rate, the percentage of valid pixels whose error is > 3 px **and**
  > 5 % of the ground truth. (MoCha's ``validate_kitti`` prints a plain bad-3 as "D1"; that is
  ``bad_3.0`` here.)

A pixel is valid where the mask (if any) is true, the ground truth is finite, and ``|gt| < max_disp``
when ``max_disp`` is given. No valid pixel gives NaN metrics (never a silent 0).
:class:`StereoEvaluator` pools pixels over images (``reset / process / evaluate``), as KITTI does.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["valid_mask", "disparity_errors", "stereo_metrics", "StereoEvaluator"]


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def valid_mask(gt, valid=None, max_disp: float | None = None) -> np.ndarray:
    """``H x W`` (or any shape) bool mask of the pixels to score."""
    g = _np(gt)
    m = np.isfinite(g)
    if valid is not None:
        v = np.asarray(valid.detach().cpu().numpy() if hasattr(valid, "detach") else valid)
        if v.shape != g.shape:
            raise ValueError(f"mask shape {v.shape} != ground-truth shape {g.shape}")
        m &= v.astype(bool)
    if max_disp is not None:
        m &= np.abs(np.where(np.isfinite(g), g, 0.0)) < max_disp
    return m


def disparity_errors(pred, gt, valid=None, max_disp: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(|pred - gt|, gt)`` over the valid pixels, as 1-D float64 arrays."""
    p, g = _np(pred), _np(gt)
    if p.shape != g.shape:
        raise ValueError(f"prediction shape {p.shape} != ground-truth shape {g.shape}")
    m = valid_mask(g, valid, max_disp)
    return np.abs(p[m] - g[m]), g[m]


def _summarise(err: np.ndarray, gt: np.ndarray, thresholds) -> dict[str, float]:
    n = err.size
    out = {"n_valid": float(n)}
    if n == 0:
        out["epe"] = math.nan
        out["d1"] = math.nan
        for t in thresholds:
            out[f"bad_{float(t)}"] = math.nan
        return out
    out["epe"] = float(err.mean())
    out["d1"] = float(100.0 * np.mean((err > 3.0) & (err > 0.05 * np.abs(gt))))
    for t in thresholds:
        out[f"bad_{float(t)}"] = float(100.0 * np.mean(err > t))
    return out


def stereo_metrics(pred, gt, valid=None, max_disp: float | None = None, thresholds=(1.0, 2.0, 3.0)) -> dict:
    """Metrics of one disparity map.

    Args:
        pred, gt: ``H x W`` (or matching shapes) disparities, numpy or torch.
        valid: optional bool mask of the same shape.
        max_disp: score only ``|gt| < max_disp`` (MoCha's evaluation uses 192).

    Returns:
        ``{"epe", "d1", "bad_1.0", ..., "n_valid"}``.

    Example:
        >>> stereo_metrics(np.array([[10.0, 20.0]]), np.array([[10.5, 24.0]]))["epe"]
        2.25
    """
    err, g = disparity_errors(pred, gt, valid, max_disp)
    return _summarise(err, g, thresholds)


class StereoEvaluator:
    """Pixel-pooled metrics over a data set: ``reset()``, ``process(pred, gt, valid)``, ``evaluate()``."""

    def __init__(self, max_disp: float | None = None, thresholds=(1.0, 2.0, 3.0)):
        self.max_disp = max_disp
        self.thresholds = tuple(thresholds)
        self.reset()

    def reset(self) -> None:
        self._err: list[np.ndarray] = []
        self._gt: list[np.ndarray] = []

    def process(self, pred, gt, valid=None) -> None:
        self.add(*disparity_errors(pred, gt, valid, self.max_disp))

    def add(self, err: np.ndarray, gt: np.ndarray) -> None:
        """Pool the pixels of one image as :func:`disparity_errors` returns them (e.g. computed in
        another process)."""
        self._err.append(err)
        self._gt.append(gt)

    def evaluate(self) -> dict:
        if not self._err:
            return _summarise(np.zeros(0), np.zeros(0), self.thresholds)
        return _summarise(np.concatenate(self._err), np.concatenate(self._gt), self.thresholds)
