"""Regenerate the four figures of docs/SYNTHETIC.md from fresh ``mocha synth`` output.

Usage: ``python tools/synth_figures.py [--out docs/images]``

Renders three small scans into a temporary folder with
:func:`mocha_mvs.data.synthetic.generate.generate_scan` (scan 1, seed 0, 400x300, training layout only)
and tiles them with :func:`mocha_mvs.viz.summary_figure`; depth and disparity go through
:func:`mocha_mvs.viz.colourise` (the project's turbo map, no surface = black). Output, all deterministic:

* ``synth_scan1_views.png``: views 1, 12, 19 of a 20-view rig (the front camera of the rig's top,
  middle and bottom rows: views 2, 23, 43 of the full 49-view rig) under light 3, and their GT depth;
* ``synth_scan1_lights.png``: view 12 of the same scan under lights 0..6;
* ``synth_hard_views.png``: the same three views of scan 1 with ``--profile hard``;
* ``synth_stereo.png``: ``--stereo`` with the default 50 mm baseline, view 0 of a 2-view rig (view 14
  of the full rig): im0, im1 and the left GT disparity.

The panels are rendered at 400x300 and shown at half size (``cv2.INTER_AREA``), the light strip at
120x90; rendered panels are rounded to multiples of ``DN_STEP`` (no visible change, a third fewer PNG
bytes), depth and disparity maps are not. 20 views instead of the full 49 keep the run short
(``num_views`` keeps the views nearest the middle of the cap, renumbered; the cameras themselves are the
full rig's). About 25 s on one core.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2
import numpy as np

from mocha_mvs.data.synthetic import layouts as L
from mocha_mvs.data.synthetic.generate import (
    STEREO_BASELINE_MM,
    dataset_rig,
    generate_scan,
    workspace_depth_range,
)
from mocha_mvs.data.synthetic.render import NUM_LIGHTS, TEST_LIGHT
from mocha_mvs.io.images import read_image, write_image
from mocha_mvs.io.pfm import read_pfm
from mocha_mvs.viz import colourise, summary_figure

SEED = 0
SCAN = 1
SIZE = (400, 300)
PANEL = (200, 150)  # shown size of the view panels
LIGHT_PANEL = (120, 90)
DN_STEP = 8  # rendered panels are rounded to multiples of 8 DN: no visible change, PNGs about 35 % smaller
NUM_VIEWS = 20
# (view of the 20-view rig, view of the full rig, row): the front camera of the top, middle and bottom rows
VIEWS = ((1, 2, "top row"), (12, 23, "middle row"), (19, 43, "bottom row"))
LIGHT_VIEW = 12
STEREO_VIEWS = 2  # the two views nearest the middle of the cap; view 0 is the full rig's view 14
STEREO_VIEW = 0


def _shrink(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _render_panel(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A rendered image at the shown size, rounded to ``DN_STEP``: the sensor noise costs most of the PNG bytes."""
    small = _shrink(image, size).astype(np.int32)
    return np.clip((small + DN_STEP // 2) // DN_STEP * DN_STEP, 0, 255).astype(np.uint8)


def _depth_rgb(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Red = near, blue = far over [lo, hi] mm, black = no surface."""
    return colourise(-depth, -hi, -lo, depth > 0)


def _views_figure(root: str, lo: float, hi: float, label: str) -> np.ndarray:
    images, depths = [], []
    for v, full, row in VIEWS:
        img = read_image(L.rect_path(root, SCAN, v, TEST_LIGHT))
        depth = read_pfm(L.depth_raw_path(root, SCAN, v))
        images.append((f"view {full} ({row}), light {TEST_LIGHT}", _render_panel(img, PANEL)))
        depths.append((f"GT depth, view {full}", _shrink(_depth_rgb(depth, lo, hi), PANEL)))
    footer = (f"{label}: scan {SCAN}, seed {SEED}, {SIZE[0]}x{SIZE[1]} shown at {PANEL[0]}x{PANEL[1]}\n"
              f"depth {lo:g}..{hi:g} mm (red = near, blue = far, black = no surface)")
    return summary_figure(images + depths, columns=len(VIEWS), scale=1, footer=footer)


def _lights_figure(root: str) -> np.ndarray:
    panels = [(f"light {k}", _render_panel(read_image(L.rect_path(root, SCAN, LIGHT_VIEW, k)), LIGHT_PANEL))
              for k in range(NUM_LIGHTS)]
    return summary_figure(panels, columns=NUM_LIGHTS, scale=1)


def _stereo_figure(root: str, baseline: float) -> np.ndarray:
    d = L.stereo_dir(root, SCAN, STEREO_VIEW)
    disp = read_pfm(d / "disp0GT.pfm")
    valid = disp > 0
    lo, hi = float(np.floor(disp[valid].min())), float(np.ceil(disp[valid].max()))
    panels = [("im0 (left, light 3)", _render_panel(read_image(d / "im0.png"), PANEL)),
              (f"im1 ({baseline:g} mm to the right)", _render_panel(read_image(d / "im1.png"), PANEL)),
              ("disp0GT (left GT disparity)", _shrink(colourise(disp, lo, hi, valid), PANEL))]
    footer = (f"scan {SCAN}, seed {SEED}, {SIZE[0]}x{SIZE[1]} shown at {PANEL[0]}x{PANEL[1]}, "
              f"baseline {baseline:g} mm\n"
              f"disparity {lo:g}..{hi:g} px (red = large = near, black = no surface)")
    return summary_figure(panels, columns=3, scale=1, footer=footer)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/images", help="folder of the PNGs (default: docs/images)")
    ap.add_argument("--workers", type=int, default=1, help="render threads (the output does not depend on it)")
    a = ap.parse_args()
    t_all = time.perf_counter()
    # One colour scale for both profiles: the full rig's workspace depth range (the Cameras/ depth line).
    lo, hi = workspace_depth_range(dataset_rig(SIZE, 49, SEED))
    figures = {}
    with tempfile.TemporaryDirectory(prefix="synth_figures_") as tmp:
        for profile in ("default", "hard"):
            t0 = time.perf_counter()
            root = os.path.join(tmp, profile)
            s = generate_scan(root, SCAN, size=SIZE, num_views=NUM_VIEWS, seed=SEED, profile=profile,
                              workers=a.workers, train_only=True)
            print(f"{profile:8s} {time.perf_counter() - t0:5.1f} s  {s.num_views} views, objects "
                  f"{', '.join(s.objects[1:])}")
            if profile == "default":
                figures["synth_scan1_views.png"] = _views_figure(root, lo, hi, "default profile")
                figures["synth_scan1_lights.png"] = _lights_figure(root)
            else:
                figures["synth_hard_views.png"] = _views_figure(root, lo, hi, "--profile hard")
        t0 = time.perf_counter()
        root = os.path.join(tmp, "stereo")
        s = generate_scan(root, SCAN, size=SIZE, num_views=STEREO_VIEWS, seed=SEED, stereo=True,
                          workers=a.workers, train_only=True, lights=(TEST_LIGHT,))
        baseline = s.baselines[STEREO_VIEW]
        print(f"stereo   {time.perf_counter() - t0:5.1f} s  {s.num_views} views, baseline {baseline:g} mm")
        assert baseline == STEREO_BASELINE_MM  # the default --baseline-range, as the caption says
        figures["synth_stereo.png"] = _stereo_figure(root, baseline)
    os.makedirs(a.out, exist_ok=True)
    for name, fig in figures.items():
        path = os.path.join(a.out, name)
        write_image(path, fig)
        print(f"wrote {path} ({fig.shape[1]}x{fig.shape[0]}, {os.path.getsize(path) // 1024} KiB)")
    print(f"total {time.perf_counter() - t_all:.1f} s")


if __name__ == "__main__":
    main()
