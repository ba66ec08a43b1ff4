"""Synthetic scenes in the exact DTU layouts, with exact ground truth (``mocha synth``).

Procedurally textured objects on a table, seen by a DTU-like 49-camera rig, ray cast with Open3D
for exact depth and shaded under 7 lighting settings; written as the MVSNet training set, the
MVSNet/PatchmatchNet test set, the DTU evaluation ground truth (STL, ObsMask, Plane) and, on
request, rectified stereo pairs with GT disparity. See ``docs/SYNTHETIC.md`` for every choice.

Usage::

    from mocha_mvs.data.synthetic import generate_scan, generate_dataset, layouts

    summary = generate_scan("/tmp/synth", scan_id=1, size=(400, 300), num_views=49, seed=0,
                            stereo=False, profile="default")
    summary.test_depth_range                 # (DEPTH_MIN, DEPTH_MAX) of scan1/cams/
    layouts.test_scan_dir("/tmp/synth", 1)   # -> /tmp/synth/scan1 (mocha_mvs.io.find_scan reads it)
    layouts.rect_path("/tmp/synth", 1, vid=0, light=3)
    layouts.depth_raw_path("/tmp/synth", 1, vid=0)   # W x H GT depth (PFM, mm)
    layouts.stl_path("/tmp/synth", 1), layouts.obsmask_path("/tmp/synth", 1), layouts.plane_path("/tmp/synth", 1)

    generate_dataset("/tmp/synth", num_scans=3, size=(400, 300))   # scans 1..3, one shared Cameras/

Lower-level pieces: ``rig.make_rig`` (cameras), ``scene.make_scene`` (meshes and materials),
``render.Renderer`` (depth maps and images for any camera), ``evalgt`` (STL thinning, ObsMask, Plane).
"""

from mocha_mvs.data.synthetic import layouts
from mocha_mvs.data.synthetic.generate import ScanSummary, dataset_rig, generate_dataset, generate_scan

__all__ = ["generate_scan", "generate_dataset", "dataset_rig", "ScanSummary", "layouts"]
