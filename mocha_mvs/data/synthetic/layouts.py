"""Paths of the DTU layouts that ``mocha synth`` writes, all under one output root.

Training layout (MVSNet ``dtu_training``)::

    Cameras/pair.txt                                    one pair file for the rig (all scans)
    Cameras/{vid:08d}_cam.txt                           K for the W x H images, "DEPTH_MIN DEPTH_INTERVAL"
    Cameras/train/{vid:08d}_cam.txt                     K for the W/4 x H/4 depth maps, same depth line
    Rectified/scan{N}_train/rect_{vid+1:03d}_{light}_r5000.png   W x H RGB, light 0..6
    Depths/scan{N}_train/depth_map_{vid:04d}.pfm        W/4 x H/4 GT depth (mm, 0 = invalid)
    Depths/scan{N}_train/depth_visual_{vid:04d}.png     W/4 x H/4 mask (255 = valid)
    Depths_raw/scan{N}/depth_map_{vid:04d}.pfm          W x H GT depth (CasMVSNet's full-resolution set)
    Depths_raw/scan{N}/depth_visual_{vid:04d}.png       W x H mask

Test layout (MVSNet/PatchmatchNet ``dtu`` test set)::

    scan{N}/images/{vid:08d}.png                        W x H, light 3
    scan{N}/cams/{vid:08d}_cam.txt                      K for W x H, "DEPTH_MIN DEPTH_MAX"
    scan{N}/pair.txt

Evaluation layout (DTU ``SampleSet/MVS Data``)::

    Points/stl/stl{N:03d}_total.ply                     zero-padded
    ObsMask/ObsMask{N}_10.mat                           not zero-padded
    ObsMask/Plane{N}.mat

Stereo layout (with ``--stereo``; Middlebury 2014 names), one rectified pair per view::

    stereo/scan{N}/{vid:08d}/im0.png im1.png            left = the view (light 3), right = shifted along +x
    stereo/scan{N}/{vid:08d}/disp0GT.pfm disp1GT.pfm    left / right GT disparity (px, 0 = invalid)
    stereo/scan{N}/{vid:08d}/calib.txt
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["TRAIN_DEPTH_DOWNSCALE", "cam_path", "train_cam_path", "train_pair_path", "rect_path", "depth_path",
           "depth_visual_path", "depth_raw_path", "depth_raw_visual_path", "test_scan_dir", "test_image_path",
           "test_cam_path", "test_pair_path", "stl_path", "obsmask_path", "plane_path", "stereo_dir"]

TRAIN_DEPTH_DOWNSCALE = 4  # MVSNet: 640x512 images, 160x128 depth maps and Cameras/train K


def _p(root: str | os.PathLike, *parts: str) -> Path:
    return Path(root).joinpath(*parts)


def train_pair_path(root) -> Path:
    return _p(root, "Cameras", "pair.txt")


def cam_path(root, vid: int) -> Path:
    return _p(root, "Cameras", f"{vid:08d}_cam.txt")


def train_cam_path(root, vid: int) -> Path:
    return _p(root, "Cameras", "train", f"{vid:08d}_cam.txt")


def rect_path(root, scan: int, vid: int, light: int) -> Path:
    return _p(root, "Rectified", f"scan{scan}_train", f"rect_{vid + 1:03d}_{light}_r5000.png")


def depth_path(root, scan: int, vid: int) -> Path:
    return _p(root, "Depths", f"scan{scan}_train", f"depth_map_{vid:04d}.pfm")


def depth_visual_path(root, scan: int, vid: int) -> Path:
    return _p(root, "Depths", f"scan{scan}_train", f"depth_visual_{vid:04d}.png")


def depth_raw_path(root, scan: int, vid: int) -> Path:
    return _p(root, "Depths_raw", f"scan{scan}", f"depth_map_{vid:04d}.pfm")


def depth_raw_visual_path(root, scan: int, vid: int) -> Path:
    return _p(root, "Depths_raw", f"scan{scan}", f"depth_visual_{vid:04d}.png")


def test_scan_dir(root, scan: int) -> Path:
    return _p(root, f"scan{scan}")


def test_image_path(root, scan: int, vid: int) -> Path:
    return _p(root, f"scan{scan}", "images", f"{vid:08d}.png")


def test_cam_path(root, scan: int, vid: int) -> Path:
    return _p(root, f"scan{scan}", "cams", f"{vid:08d}_cam.txt")


def test_pair_path(root, scan: int) -> Path:
    return _p(root, f"scan{scan}", "pair.txt")


def stl_path(root, scan: int) -> Path:
    return _p(root, "Points", "stl", f"stl{scan:03d}_total.ply")


def obsmask_path(root, scan: int) -> Path:
    return _p(root, "ObsMask", f"ObsMask{scan}_10.mat")


def plane_path(root, scan: int) -> Path:
    return _p(root, "ObsMask", f"Plane{scan}.mat")


def stereo_dir(root, scan: int, vid: int) -> Path:
    return _p(root, "stereo", f"scan{scan}", f"{vid:08d}")
