"""Tanks and Temples, MVSNet-preprocessed scenes -> the leaderboard's ``{Scene}.ply`` and ``.log`` (``mocha tnt``).

Input, per scene (``ROOT/{split}/{Scene}``, split ``intermediate`` or ``advanced``)::

    images/{view:08d}.jpg        1920x1080
    cams/{view:08d}_cam.txt      K for 1920x1080, world-to-camera, "DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX"
    pair.txt
    ../short_range_cameras/cams_{scene}/   the intermediate scenes' short-range cams (MVSNet's zip)

Per scene, with the settings of ``configs/datasets/tnt.yaml`` (:mod:`mocha_mvs.testsets.config`):

1. :func:`mocha_mvs.inference.run_mvs`: every view of ``pair.txt`` as reference with its best
   ``views - 1`` sources, at ``image_size`` (resized, K scaled by the model's rule), each view's own
   depth range from its cam file's 4-value line (a 2-value line is refused: its far end would
   depend on a plane count the file does not give). Depth maps under ``OUT/work/{split}/{Scene}/``.
2. ``OUT/{split}/{Scene}.log``: one entry per image of ``images/``, in order, camera-to-world
   (:mod:`mocha_mvs.io.trajectory`), which the leaderboard uses to align the cloud with its GT. An
   image without a cam file gets the toolbox's ``k -1 0`` and the identity (and a warning), since the
   log is read by position; images numbered with a gap are refused before anything runs, since the
   position of every later image in the scene would be unknown.
3. :func:`mocha_mvs.fusion.fuse.fuse_to_ply`: ``OUT/{split}/{Scene}.ply`` with the config's thresholds
   and the scene's ``min_views``.

A scene whose ``.ply`` and ``.log`` both exist is skipped, and ``run_mvs`` skips finished views, so
rerunning the same command continues where it stopped. Every file is written atomically. What a scene's
depth maps and fusion were made with is recorded in ``OUT/work/{split}/{Scene}.settings.json``
(:class:`~mocha_mvs.testsets.common.SceneSettingsRecord`); a rerun with other weights, views, image size or
iterations (or, for a finished scene, other fusion settings) is refused before anything runs, unless
``overwrite`` redoes those scenes from scratch.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io.cams import DepthLine
from mocha_mvs.testsets.common import DatasetRun, LazyModel, SceneResult, SceneSettingsRecord, fusion_config, views_for
from mocha_mvs.testsets.config import DatasetConfig, SceneSettings, load_dataset_config, select_scenes

__all__ = ["tnt_paths", "scene_cam_dir", "scene_log_entries", "run_tnt"]


def tnt_paths(out: str | os.PathLike, split: str, scene: str) -> dict[str, str]:
    """Where :func:`run_tnt` writes a scene: ``ply``, ``log`` (the submission) and ``depths`` (work)."""
    out = os.fspath(out)
    return {"ply": os.path.join(out, split, f"{scene}.ply"), "log": os.path.join(out, split, f"{scene}.log"),
            "depths": os.path.join(out, "work", split, scene)}


def scene_cam_dir(cfg: DatasetConfig, scene: SceneSettings) -> str:
    """The scene's camera folder, relative to its folder (the split's ``cam_dir`` with the name filled in)."""
    return cfg.split(scene.split).cam_dir.format(scene=scene.name, scene_lower=scene.name.lower())


def scene_log_entries(layout) -> tuple[list, list[str]]:
    """The ``.log`` entries of a scene, one per image of ``images/``
    (:func:`~mocha_mvs.io.trajectory.entries_for_images`), and the names of the images without a camera.

    Raises:
        MochaInputError: the images are not numbered 0 .. N-1 (names the missing ones).
    """
    from mocha_mvs.io.scan import scan_images
    from mocha_mvs.io.trajectory import entries_for_images

    images = scan_images(layout.root)
    count = max(images) + 1 if images else 0
    missing = [f"{v:08d}" for v in range(count) if v not in images]
    if missing:
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise MochaInputError(f"{os.path.join(layout.root, 'images')}: no image {shown}; the .log needs an entry "
                              f"for every image of the scene in order, so images 0..{count - 1} must all be there")
    poses = {v: layout.camera(v).cam_T_world for v in layout.view_ids}
    poseless = [os.path.basename(images[v]) for v in sorted(set(images) - set(poses))]
    return entries_for_images(count, poses), poseless


def _check_scene(root: str, cfg: DatasetConfig, scene: SceneSettings, config_path: str):
    """(scene folder, camera folder relative to it), after reading every camera (the 4-value depth line
    required); errors name the folder or file."""
    from mocha_mvs.io.scan import find_scan

    folder = os.path.join(root, scene.split, scene.name)
    if not os.path.isdir(folder):
        raise MochaInputError(f"{folder}: scene folder not found (expected ROOT/{scene.split}/{scene.name} with "
                              "images/, cams/, pair.txt)")
    cam_dir = scene_cam_dir(cfg, scene)
    cams = os.path.normpath(os.path.join(folder, cam_dir))
    if not os.path.isdir(cams):
        hint = ""
        if "short_range" in cam_dir:
            hint = (" (MVSNet's short_range_caemeras_for_mvsnet.zip, unpacked in ROOT/intermediate/; or set the "
                    f"split's cam_dir to cams in {config_path})")
        raise MochaInputError(f"{cams}: camera folder not found{hint}")
    layout = find_scan(folder, cam_dir=cam_dir, check_sizes=False)
    for v in layout.view_ids:
        cam = layout.camera(v)
        if cam.depth_line != DepthLine.MIN_INTERVAL_NUM_MAX:
            raise MochaFormatError(layout.cams[v], f"expected the 4-value depth line 'DEPTH_MIN DEPTH_INTERVAL "
                                   f"DEPTH_NUM DEPTH_MAX' of the T&T cams, found {cam.depth_line.value}")
    scene_log_entries(layout)  # a gap in the image numbering is refused now, not after the depth maps
    return folder, cam_dir


def run_tnt(root: str | os.PathLike, out: str | os.PathLike, *, weights: str | os.PathLike,
            config: str | os.PathLike | None = None, splits: list[str] | None = None, scenes: list[str] | None = None,
            image_size: str | tuple[int, int] | None = None, views: int | None = None, conf_thresh: float | None = None,
            no_confidence: bool = False, iters: int | None = None, device: str = "cpu", precision: str = "fp32",
            overwrite: bool = False, progress: bool = False, say: Callable[[str], None] = print) -> DatasetRun:
    """Run the Tanks and Temples scenes of ``config`` under ``root`` into ``out`` (see the module docstring).

    Args:
        root: the T&T root (``intermediate/``, ``advanced/``).
        out: output folder (``{split}/{Scene}.ply`` and ``.log``, ``work/``).
        weights: MVS checkpoint (path or bundled name).
        config: the settings file (default ``configs/datasets/tnt.yaml``).
        splits, scenes: run only these splits or scenes (default: every scene of the config);
            a scene the config does not list is an error naming the config.
        image_size, views, conf_thresh: replace the config's (W, H) (or ``"WxH"``), views per depth map and
            confidence threshold; ``no_confidence`` fuses without the confidence filter.
        iters: update iterations (default: the checkpoint's).
        device, precision: where the depth maps and the fusion run, and the network's autocast.
        overwrite: redo from scratch (work folder and outputs deleted) the scenes whose files were made with
            other settings; without it such a scene is an error (module docstring).
        progress: a progress bar per scene.
        say: receives one line per stage.

    Raises:
        MochaInputError, MochaFormatError: bad options or inputs, before any scene runs.
    """
    from mocha_mvs.config import check_iters
    from mocha_mvs.device import autocast_dtype, resolve_device
    from mocha_mvs.fusion.fuse import fuse_to_ply
    from mocha_mvs.inference import run_mvs, target_size
    from mocha_mvs.io.scan import find_scan
    from mocha_mvs.io.trajectory import write_trajectory_log

    cfg, cfg_path = load_dataset_config(config, "tnt")
    chosen = select_scenes(cfg, cfg_path, splits=splits, scenes=scenes)
    size = cfg.image_size if image_size is None else image_size
    if size is not None:  # checked (and "WxH" read) before any scene; (0, 0) is never the files' size
        size = target_size(0, 0, size, None, "--image-size" if image_size is not None else cfg_path)
    check_iters(iters)
    torch_device = resolve_device(device)
    autocast_dtype(precision)
    model = LazyModel(weights=weights, device=torch_device)
    root = os.fspath(root)
    run = DatasetRun(dataset="tnt", out=os.fspath(out), config=cfg_path)
    todo = []
    for scene in chosen:  # every input and earlier result checked before hours of depth maps start
        paths = tnt_paths(out, scene.split, scene.name)
        record = SceneSettingsRecord(
            work=paths["depths"], outputs=[paths["ply"], paths["log"]],
            depth_maps={"weights": os.fspath(weights), "weights_sha256": model.sha256,
                        "views": cfg.views_of(scene) if views is None else int(views),
                        "image_size": None if size is None else list(size), "iters": iters},
            fusion=fusion_config(cfg, scene, conf_thresh, no_confidence))
        redo = record.check(f"{scene.split}/{scene.name}", overwrite)
        if record.finished and not redo:
            run.scenes.append(SceneResult(scene=scene.name, split=scene.split, outputs=[paths["ply"], paths["log"]],
                                          skipped=True))
        else:
            todo.append((scene, paths, record, redo, *_check_scene(root, cfg, scene, cfg_path)))
    for scene, paths, record, redo, folder, cam_dir in todo:
        start = time.perf_counter()
        layout = find_scan(folder, cam_dir=cam_dir)  # now with every image checked against its K
        n = views_for(cfg, scene, layout, views, say)
        record.start(redo)  # the record before any file of the scene (with redo, after deleting the old ones)
        say(f"{scene.split}/{scene.name}: depth maps of {len(layout.pairs)} views ({n} per depth map) ...")
        mvs = run_mvs(model(), layout, paths["depths"], views=n, iters=iters, image_size=size, progress=progress,
                      device=torch_device, precision=precision)
        say(mvs.summary())
        entries, poseless = scene_log_entries(layout)
        if poseless:
            say(f"warning: {scene.split}/{scene.name}: {len(poseless)} images without a camera in {cam_dir}/ "
                f"({', '.join(poseless[:5])}{' ...' if len(poseless) > 5 else ''}): their .log entries are "
                "'k -1 0' with the identity, as the T&T toolbox writes for an image without a pose")
        write_trajectory_log(paths["log"], entries)
        fused = fuse_to_ply(folder, paths["depths"], paths["ply"], cam_dir=cam_dir, device=torch_device,
                            config=fusion_config(cfg, scene, conf_thresh, no_confidence),
                            label=f"{scene.split}/{scene.name}", log=say)
        say(fused.summary())
        run.scenes.append(SceneResult(scene=scene.name, split=scene.split, outputs=[paths["ply"], paths["log"]],
                                      skipped=False, points=int(fused.points), views=n,
                                      seconds=time.perf_counter() - start))
    run.sort_as(cfg)
    return run
