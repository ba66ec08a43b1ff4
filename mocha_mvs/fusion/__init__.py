"""Depth-map fusion into point clouds (``mocha fuse``).

``config`` (modes and defaults), ``consistency`` (the vectorised torch check), ``inputs`` (validated
scan and depth maps), ``fuse`` (the scan driver), ``postprocess`` (Open3D clean-up), ``reference``
(the slow numpy version the tests compare against), ``analytic_scene`` (exact test scenes).
"""

from mocha_mvs.fusion.config import MODES, FusionConfig, Level, levels_for
from mocha_mvs.fusion.fuse import FusionResult, ViewStats, fuse_scan, official_name, write_cloud
from mocha_mvs.fusion.inputs import FusionInputs, open_inputs

__all__ = ["MODES", "FusionConfig", "Level", "levels_for", "FusionResult", "ViewStats", "fuse_scan",
           "official_name", "write_cloud", "FusionInputs", "open_inputs"]
