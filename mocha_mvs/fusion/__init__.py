"""Depth-map fusion into point clouds (``mocha fuse``).

``config`` (modes and defaults), ``consistency`` (the vectorised torch check), ``inputs`` (validated
scan and depth maps), ``fuse`` (the scan driver; ``fuse_to_ply``: files in, one PLY out),
``postprocess`` (Open3D clean-up), ``reference`` (the slow numpy version the tests compare against),
``analytic_scene`` (exact test scenes).
"""

from mocha_mvs.fusion.config import MODES, FusionConfig, Level, levels_for
from mocha_mvs.fusion.fuse import (
    FusedPly,
    FusionResult,
    ViewStats,
    console_log,
    fuse_scan,
    fuse_to_ply,
    official_name,
    write_cloud,
)
from mocha_mvs.fusion.inputs import FusionInputs, open_inputs

__all__ = ["MODES", "FusionConfig", "Level", "levels_for", "FusionResult", "ViewStats", "FusedPly", "fuse_scan",
           "fuse_to_ply", "console_log", "official_name", "write_cloud", "FusionInputs", "open_inputs"]
