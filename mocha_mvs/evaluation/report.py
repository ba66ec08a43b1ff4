"""DTU evaluation reports: the per-scan and mean table (Markdown, CSV, JSON) and error-coloured clouds.

``results.json`` is shaped ``{"scans": {"1": {"acc": ..., "comp": ..., "overall": ..., "n_data": ...,
"n_stl": ..., ...}}, "mean": {"acc": ..., "comp": ..., "overall": ..., "n_scans": ...}, "settings":
{...}}``; NaN (a scan with nothing counted) is written as ``null``. Every file is written atomically.

The coloured clouds follow the official ``BaseEval2Obj_web.m``: with ``a = min(d, 10) / 10``, points
that count (reconstruction points in the mask, STL points above the plane) go from white (0 mm) to
red (10 mm or more), the others from blue to green.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mocha_mvs.evaluation.dtu import ScanResult
from mocha_mvs.io.atomic import atomic_open
from mocha_mvs.io.ply import write_ply

__all__ = ["COLUMNS", "error_colours", "markdown_table", "mean_row", "write_error_plys", "write_results"]

COLUMNS = ("acc", "comp", "overall", "n_data", "n_stl", "median_acc", "median_comp", "var_acc", "var_comp",
           "n_in", "n_reduced")
_MEAN_KEYS = ("acc", "comp", "overall", "median_acc", "median_comp")
VIS_MAX = 10.0  # mm, BaseEval2Obj_web.m's dist_tresshold


def mean_row(results: Sequence[ScanResult]) -> dict[str, float | int]:
    """The mean over scans of acc, comp, overall and the medians (the papers' final numbers)."""
    row: dict[str, float | int] = {k: float(np.mean([getattr(r, k) for r in results])) for k in _MEAN_KEYS}
    row["n_scans"] = len(results)
    return row


def _fmt(v: float | int, digits: int = 4) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return "nan" if math.isnan(v) else f"{v:.{digits}f}"


def markdown_table(results: Sequence[ScanResult], method: str = "") -> str:
    """The per-scan table with a mean row, in mm, as GitHub Markdown."""
    head = ("scan", "acc", "comp", "overall", "n_data", "n_stl", "median acc", "median comp")
    lines = [f"| {' | '.join(head)} |", "|" + "---|" * len(head)]
    for r in results:
        cells = (str(r.scan), _fmt(r.acc), _fmt(r.comp), _fmt(r.overall), _fmt(r.n_data), _fmt(r.n_stl),
                 _fmt(r.median_acc), _fmt(r.median_comp))
        lines.append(f"| {' | '.join(cells)} |")
    m = mean_row(results)
    cells = (f"**mean** ({m['n_scans']})", f"**{_fmt(m['acc'])}**", f"**{_fmt(m['comp'])}**",
             f"**{_fmt(m['overall'])}**", "", "", _fmt(m["median_acc"]), _fmt(m["median_comp"]))
    lines.append(f"| {' | '.join(cells)} |")
    title = f"DTU evaluation{f' of {method}' if method else ''} (mm)"
    return title + "\n\n" + "\n".join(lines) + "\n"


def _json_value(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def _csv_cell(v) -> str:
    """Full precision (repr) for floats, so the CSV carries the same numbers as the JSON."""
    return repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)


def write_results(out_dir: str | os.PathLike, results: Sequence[ScanResult],
                  settings: dict | None = None) -> tuple[Path, Path]:
    """Write ``results.csv`` and ``results.json`` into ``out_dir`` (atomically) and return their paths."""
    out = Path(out_dir)
    rows = {str(r.scan): {k: _json_value(getattr(r, k)) for k in COLUMNS} for r in results}
    for r in results:
        if "total" in r.seconds:
            rows[str(r.scan)]["seconds"] = round(r.seconds["total"], 3)
            rows[str(r.scan)]["stage_seconds"] = {k: round(v, 3) for k, v in r.seconds.items() if k != "total"}
    doc = {"scans": rows, "mean": {k: _json_value(v) for k, v in mean_row(results).items()}}
    if settings:
        doc["settings"] = settings
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("scan", *COLUMNS, "seconds"))
    for r in results:
        writer.writerow((r.scan, *(_csv_cell(getattr(r, k)) for k in COLUMNS), _csv_cell(r.seconds.get("total", ""))))
    m = mean_row(results)
    writer.writerow(("mean", *(_csv_cell(m[k]) if k in m else "" for k in COLUMNS), ""))
    csv_path, json_path = out / "results.csv", out / "results.json"
    with atomic_open(csv_path, "w") as f:
        f.write(buf.getvalue())
    with atomic_open(json_path, "w") as f:
        json.dump(doc, f, indent=1, allow_nan=False)
        f.write("\n")
    return csv_path, json_path


def error_colours(d: np.ndarray, counted: np.ndarray, vis_max: float = VIS_MAX) -> np.ndarray:
    """BaseEval2Obj_web.m's colours: N x 3 float in [0, 1] (white to red if counted, blue to green if not).

    Args:
        d: N distances (mm).
        counted: N bool, the points that enter the statistics' mask or plane test.
        vis_max: the distance that gets the full colour.
    """
    a = (np.minimum(d, vis_max) / vis_max)[:, None]
    counted_rgb = np.array([1.0, 0.0, 0.0]) * a + np.array([1.0, 1.0, 1.0]) * (1 - a)
    other_rgb = np.array([0.0, 1.0, 0.0]) * a + np.array([0.0, 0.0, 1.0]) * (1 - a)
    return np.where(counted[:, None], counted_rgb, other_rgb)


def write_error_plys(out_dir: str | os.PathLike, result: ScanResult, stl: np.ndarray, method: str,
                     vis_max: float = VIS_MAX) -> tuple[Path, Path]:
    """Write ``{method}{scan:03d}_acc.ply`` (reduced reconstruction coloured by its distance to the STL)
    and ``{method}{scan:03d}_comp.ply`` (STL coloured by its distance to the reconstruction).

    Needs a result computed with ``return_distances=True``.
    """
    if result.d_data is None:
        raise ValueError("write_error_plys needs a ScanResult computed with return_distances=True")
    out = Path(out_dir)
    acc_path = out / f"{method}{result.scan:03d}_acc.ply"
    comp_path = out / f"{method}{result.scan:03d}_comp.ply"
    write_ply(acc_path, result.reduced_xyz, rgb=error_colours(result.d_data, result.data_in_mask, vis_max))
    write_ply(comp_path, stl, rgb=error_colours(result.d_stl, result.stl_above_plane, vis_max))
    return acc_path, comp_path
