"""File formats: MVSNet cams, pair.txt, PFM, PLY, images, scan layouts. One error type for all."""

from mocha_mvs.io.cams import CamFile, DepthLine, read_cam, write_cam
from mocha_mvs.io.images import read_image, read_mask, write_image
from mocha_mvs.io.pairs import ViewPairs, read_pair, write_pair
from mocha_mvs.io.pfm import read_pfm, write_pfm
from mocha_mvs.io.ply import PointCloud, read_ply, write_ply

__all__ = [
    "CamFile", "DepthLine", "read_cam", "write_cam",
    "read_image", "read_mask", "write_image",
    "ViewPairs", "read_pair", "write_pair",
    "read_pfm", "write_pfm",
    "PointCloud", "read_ply", "write_ply",
]
