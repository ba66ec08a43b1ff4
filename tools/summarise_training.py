"""Summarise a `mocha train` run's metrics.jsonl for docs/TRAINING.md: loss by step window and validations.

Usage: ``python tools/summarise_training.py runs/zoo/mvs_tiny_synth [--window 25] [--png curves.png]``;
prints Markdown. ``--png`` also draws the curves (the training loss on a log scale, the first
validation metric) with OpenCV, which every machine of the project has (matplotlib is not a dependency).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics

import cv2
import numpy as np

from mocha_mvs.io.atomic import atomic_write_bytes

PANEL_W, PANEL_H = 640, 220
MARGIN = {"left": 70, "right": 15, "top": 25, "bottom": 28}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run", help="the run's out_dir (holds metrics.jsonl)")
    ap.add_argument("--window", type=int, default=25, help="steps per loss row")
    ap.add_argument("--png", help="also write the curves to this PNG")
    a = ap.parse_args()
    train, val = [], []
    with open(os.path.join(a.run, "metrics.jsonl")) as f:
        for line in f:
            rec = json.loads(line)
            (val if "val" in rec else train).append(rec)
    print("| steps | mean loss | mean grad norm | lr at end |\n|---|---|---|---|")
    for start in range(0, len(train), a.window):
        chunk = train[start:start + a.window]
        print(f"| {chunk[0]['step']}-{chunk[-1]['step']} | {statistics.mean(r['loss'] for r in chunk):.4g} | "
              f"{statistics.mean(r['grad_norm'] for r in chunk):.3g} | {chunk[-1]['lr']:.2e} |")
    if val:
        keys = [k for k in val[0]["val"] if k != "n_valid"]
        print(f"\n| step | {' | '.join(keys)} | val s |\n|---|{'---|' * (len(keys) + 1)}")
        for r in val:
            cells = " | ".join(f"{r['val'][k]:.4g}" for k in keys)
            print(f"| {r['step']} | {cells} | {r.get('val_s', float('nan')):.1f} |")
    if a.png:
        write_curves(a.png, train, val, os.path.basename(os.path.normpath(a.run)))


def write_curves(path: str, train: list[dict], val: list[dict], title: str) -> None:
    """One panel per curve, stacked: log10 of the training loss by step, then the first validation metric."""
    panels = [(f"{title}: training loss (log10)",
               [(r["step"], math.log10(r["loss"])) for r in train if math.isfinite(r["loss"]) and r["loss"] > 0])]
    if val:
        key = next(k for k in val[0]["val"] if k != "n_valid")
        panels.append((f"{title}: validation {key}",
                       [(r["step"], r["val"][key]) for r in val if isinstance(r["val"].get(key), (int, float))]))
    canvas = np.full((PANEL_H * len(panels), PANEL_W, 3), 255, np.uint8)
    for i, (name, points) in enumerate(panels):
        _panel(canvas[i * PANEL_H:(i + 1) * PANEL_H], name, points)
    ok, png = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {path}")
    atomic_write_bytes(path, png.tobytes())


def _panel(img: np.ndarray, name: str, points: list[tuple[float, float]]) -> None:
    h, w = img.shape[:2]
    x_lo, x_hi, y_lo, y_hi = MARGIN["left"], w - MARGIN["right"], MARGIN["top"], h - MARGIN["bottom"]
    black, font = (0, 0, 0), cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (x_lo, y_lo), (x_hi, y_hi), black, 1)
    cv2.putText(img, name, (x_lo, 17), font, 0.45, black, 1, cv2.LINE_AA)
    if not points:
        return
    xs, ys = np.asarray(points, dtype=np.float64).T
    # A flat or one-point curve still needs a non-zero span to be scaled onto the panel.
    x0, x1 = xs.min(), max(xs.max(), xs.min() + 1)
    y0, y1 = ys.min(), max(ys.max(), ys.min() + 1e-9)
    px = x_lo + (xs - x0) / (x1 - x0) * (x_hi - x_lo)
    py = y_hi - (ys - y0) / (y1 - y0) * (y_hi - y_lo)
    xy = np.stack([px, py], 1).round().astype(np.int32)
    cv2.polylines(img, [xy], False, (200, 80, 0), 1, cv2.LINE_AA)
    if len(xy) <= 50:  # validations are few: mark each (a single one draws no line)
        for x, y in xy:
            cv2.circle(img, (int(x), int(y)), 3, (200, 80, 0), -1, cv2.LINE_AA)
    for value, y in ((ys.max(), y_lo + 10), (ys.min(), y_hi)):
        cv2.putText(img, f"{value:.3g}", (4, y), font, 0.4, black, 1, cv2.LINE_AA)
    for value, x in ((xs.min(), x_lo), (xs.max(), x_hi - 40)):
        cv2.putText(img, f"{value:.0f}", (x, h - 10), font, 0.4, black, 1, cv2.LINE_AA)


if __name__ == "__main__":
    main()
