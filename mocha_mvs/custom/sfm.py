"""Structure from motion on CPU through pycolmap, then the COLMAP import (``mocha sfm``).

Stages, each timed, each skipped when its output is already there (so an interrupted run resumes):

1. ``features``: SIFT extraction into ``OUT/database.db`` (one camera per image unless
   ``single_camera``; ``max_size`` caps the extraction resolution, keypoints stay in full-size pixels).
2. ``matching``: exhaustive (every pair; unordered photos) or sequential (each image with its next
   ``overlap``; video or ordered shots), with geometric verification.
3. ``mapping``: incremental mapping. COLMAP may split the images into several models; the one with the
   most registered images is kept and written, binary, to ``OUT/sparse/``.
4. ``undistortion``: COLMAP's undistorter (pinhole cameras, no blank pixels) into ``OUT/undistorted/``
   (``images/``, ``sparse/``).
5. ``import``: :func:`mocha_mvs.custom.colmap_import.import_colmap` into ``OUT/scan/``.

``features`` to ``mapping`` rerun together when ``OUT/sparse/`` is missing (a database left by a
crash is deleted first); every stage writes into a temporary folder renamed at its end. pycolmap is
an optional dependency (``pip install -e '.[sfm]'``), imported when a stage runs.

A new ``OUT`` is built as ``OUT.partial`` and renamed to ``OUT`` once every stage has finished
(:func:`staged_output`), so a failed run leaves no ``OUT``. When it fails after some stages finished,
``OUT.partial`` is kept and the error line says so: the same command resumes from it (also after a
``kill -9``).

Deterministic by default: features, matching and mapping run on one thread with COLMAP's seed fixed
(its RANSAC and bundle adjustment are otherwise reordered by the threads' scheduling, and the model
changes run to run); ``deterministic=False`` (``--fast-nondeterministic``) gives them every thread.
The undistortion works image by image, so it keeps its threads either way.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from mocha_mvs.custom.colmap_import import ColmapImport, import_colmap
from mocha_mvs.errors import MochaError, MochaInputError
from mocha_mvs.io.atomic import atomic_folder
from mocha_mvs.io.colmap import read_colmap_model

__all__ = ["SFM_CAMERA_MODELS", "MATCHERS", "SfmResult", "require_pycolmap", "list_images", "run_sfm", "sfm_paths",
           "sfm_finished_stages", "staged_output"]

# The models COLMAP's mapper refines and its undistorter turns into pinhole cameras.
SFM_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV",
                     "OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")
MATCHERS = ("exhaustive", "sequential")
_PHOTO_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
_INSTALL = "pip install -e '.[sfm]' (in a clone) or pip install 'pycolmap>=4.2,<5'"


@dataclass
class SfmResult:
    """What :func:`run_sfm` did: image counts, the kept model, per-stage seconds (skipped stages absent)."""

    out: str
    num_images: int
    num_registered: int
    num_points: int
    num_models: int | None
    seconds: dict[str, float] = field(default_factory=dict)
    skipped_stages: list[str] = field(default_factory=list)
    scan: ColmapImport | None = None

    def summary(self) -> str:
        models = "" if self.num_models is None else f" (largest of {self.num_models} models)"
        times = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())
        lines = [f"sfm: {self.num_registered} of {self.num_images} images registered, {self.num_points} points"
                 f"{models} -> {os.path.join(self.out, 'scan')}; {times or 'every stage was done already'}"]
        if self.skipped_stages:
            lines.append(f"sfm: skipped (outputs exist): {', '.join(self.skipped_stages)}")
        return "\n".join(lines)


def sfm_paths(out: str | os.PathLike) -> dict[str, str]:
    """The files and folders :func:`run_sfm` writes under ``out``."""
    out = os.fspath(out)
    return {"database": os.path.join(out, "database.db"), "sparse": os.path.join(out, "sparse"),
            "undistorted": os.path.join(out, "undistorted"), "scan": os.path.join(out, "scan")}


def require_pycolmap():
    """The pycolmap module, or a one-line :class:`MochaInputError` saying how to install it."""
    try:
        import pycolmap
    except ImportError:
        raise MochaInputError(f"mocha sfm needs pycolmap, which is not installed: {_INSTALL}") from None
    return pycolmap


def list_images(images_dir: str | os.PathLike) -> list[str]:
    """Sorted names of the photos directly in ``images_dir`` (.png .jpg .jpeg .tif .tiff .bmp, any case)."""
    images_dir = os.fspath(images_dir)
    if not os.path.isdir(images_dir):
        raise MochaInputError(f"{images_dir}: image folder not found")
    names = sorted(n for n in os.listdir(images_dir)
                   if n.lower().endswith(_PHOTO_EXTENSIONS) and os.path.isfile(os.path.join(images_dir, n)))
    if len(names) < 2:
        raise MochaInputError(f"{images_dir}: found {len(names)} images ({', '.join(_PHOTO_EXTENSIONS)}); structure "
                              "from motion needs at least 2, and an MVS scan many more")
    return names


def sfm_finished_stages(out: str | os.PathLike) -> list[str]:
    """The stages of :func:`run_sfm` whose outputs are complete under ``out``."""
    paths = sfm_paths(out)
    done = ["features", "matching", "mapping"] if _model_complete(paths["sparse"]) else []
    if _model_complete(os.path.join(paths["undistorted"], "sparse")):
        done.append("undistortion")
    if os.path.isdir(paths["scan"]):
        done.append("import")
    return done


@contextlib.contextmanager
def staged_output(out: str | os.PathLike, finished: Callable[[str], list[str]],
                  say: Callable[[str], None] = print) -> Iterator[str]:
    """Yield the folder to build ``out`` in: ``out`` itself when it already holds files (a finished run or
    one to continue), else ``out.partial``, renamed to ``out`` when the ``with`` block succeeds.

    On an exception ``out.partial`` is deleted when ``finished(out.partial)`` is empty; otherwise it is
    kept for the rerun to resume, and a :class:`MochaError` is raised again with that said at the end of
    its line (other exceptions pass unchanged: their traceback is the report).
    """
    out = os.path.normpath(os.fspath(out))
    if os.path.isdir(out) and os.listdir(out):
        yield out
        return
    work = out + ".partial"
    if os.path.isdir(work):
        say(f"resuming in {work} (left by an earlier run: {', '.join(finished(work)) or 'no stage'} finished)")
    os.makedirs(work, exist_ok=True)
    try:
        yield work
    except BaseException as e:
        done = finished(work)
        if not done:
            shutil.rmtree(work, ignore_errors=True)
            raise
        if isinstance(e, MochaError):
            raise MochaInputError(f"{e} [finished stages ({', '.join(done)}) kept in {work}; the same command "
                                  "resumes from them]") from None
        raise
    if os.path.isdir(out):
        os.rmdir(out)  # empty (checked above); a rename onto a folder needs none there on Windows
    os.replace(work, out)


# Looser than COLMAP's defaults (30 inliers, ratio 0.25, 3 trials) for one more pass over the photos the
# first pass left out: at the defaults DTU's 49 images register 48 and a 16-view ring 10; with these all
# register, and the camera errors against DTU barely move (docs/BENCHMARKS.md), so they admit no bad pose there.
_RETRY_MIN_INLIERS, _RETRY_MIN_INLIER_RATIO, _RETRY_TRIALS = 15, 0.1, 10


def _retry_unregistered(pycolmap, db: str, images_dir: str, model, options, out: str, seed: int):
    """``model`` continued by one more mapping pass with looser pose thresholds; kept only when it
    registers more images."""
    start, dest = os.path.join(out, ".retry_in.tmp"), os.path.join(out, ".retry.tmp")
    for d in (start, dest):
        shutil.rmtree(d, ignore_errors=True)
        os.makedirs(d)
    try:
        model.write(start)
        options.mapper.abs_pose_min_num_inliers = _RETRY_MIN_INLIERS
        options.mapper.abs_pose_min_inlier_ratio = _RETRY_MIN_INLIER_RATIO
        options.mapper.max_reg_trials = _RETRY_TRIALS
        pycolmap.set_random_seed(seed)
        models = pycolmap.incremental_mapping(db, images_dir, dest, options=options, input_path=start)
        if models:
            again = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
            if again.num_reg_images() > model.num_reg_images():
                return again
        return model
    finally:
        for d in (start, dest):
            shutil.rmtree(d, ignore_errors=True)


def _images_with_features(pycolmap, db: str) -> int:
    database = pycolmap.Database.open(db)
    try:
        return sum(1 for im in database.read_all_images() if database.num_keypoints_for_image(im.image_id) > 0)
    finally:
        database.close()


def _model_complete(folder: str) -> bool:
    return all(os.path.isfile(os.path.join(folder, f"{n}.bin")) or os.path.isfile(os.path.join(folder, f"{n}.txt"))
               for n in ("cameras", "images", "points3D"))


def run_sfm(images_dir: str | os.PathLike, out: str | os.PathLike, *, matcher: str = "exhaustive",
            max_size: int | None = None, camera_model: str = "SIMPLE_RADIAL", single_camera: bool = False,
            overlap: int = 10, threads: int | None = None, seed: int = 0, deterministic: bool = True,
            num_src: int = 10,
            depth_percentiles: tuple[float, float] | None = None, margin: float | None = None,
            verbose: bool = False, staged: bool = True, say: Callable[[str], None] = print) -> SfmResult:
    """Photos in ``images_dir`` -> COLMAP model -> MVSNet-format scan, under ``out`` (see the module docstring).

    Args:
        matcher: ``exhaustive`` or ``sequential`` (``overlap`` neighbours each).
        max_size: longest side for feature extraction and for the scan's images (default: full size).
        camera_model: the COLMAP model to estimate (:data:`SFM_CAMERA_MODELS`; SIMPLE_RADIAL, COLMAP's
            default, suits most photos).
        single_camera: all photos share one camera (same body, lens and zoom).
        threads: CPU threads (default: all); with ``deterministic`` only the undistortion uses them.
        seed: COLMAP's random seed.
        deterministic: features, matching and mapping on one thread, for a byte-identical model run to run.
        num_src, depth_percentiles, margin: passed to the import (None: its defaults).
        verbose: show COLMAP's own log (stderr).
        staged: build a new ``out`` as ``out.partial`` (:func:`staged_output`); False works in ``out`` itself,
            for a caller that stages the folder around more stages (``mocha reconstruct``).
        say: receives the progress lines.

    Raises:
        MochaInputError: pycolmap missing, bad options, too few images, or fewer than 2 registered.
    """
    images_dir, out = os.fspath(images_dir), os.fspath(out)
    names = check_sfm_options(images_dir, out, matcher, camera_model, max_size, overlap)
    stage = staged_output(out, sfm_finished_stages, say=say) if staged else contextlib.nullcontext(out)
    with stage as work:
        result = _sfm_stages(images_dir, work, names, matcher=matcher, max_size=max_size, camera_model=camera_model,
                             single_camera=single_camera, overlap=overlap, threads=threads, seed=seed,
                             deterministic=deterministic, num_src=num_src, depth_percentiles=depth_percentiles,
                             margin=margin, verbose=verbose, say=say)
    result.out = out
    return result


def check_sfm_options(images_dir: str, out: str, matcher: str, camera_model: str, max_size: int | None,
                      overlap: int) -> list[str]:
    """The photos' names, once the options are checked (before any folder is made)."""
    if matcher not in MATCHERS:
        raise MochaInputError(f"--matcher {matcher!r}: expected one of {', '.join(MATCHERS)}")
    if camera_model not in SFM_CAMERA_MODELS:
        raise MochaInputError(f"--camera-model {camera_model!r}: expected one of {', '.join(SFM_CAMERA_MODELS)}")
    if max_size is not None and max_size < 32:
        raise MochaInputError(f"--max-size must be >= 32, got {max_size}")
    if overlap < 1:
        raise MochaInputError(f"--overlap must be >= 1 (neighbours per image of the sequential matcher), got {overlap}")
    names = list_images(images_dir)
    if os.path.abspath(out) == os.path.abspath(images_dir):
        raise MochaInputError(f"{out}: the output folder must not be the image folder")
    return names


def _sfm_stages(images_dir: str, out: str, names: list[str], *, matcher: str, max_size: int | None,
                camera_model: str, single_camera: bool, overlap: int, threads: int | None, seed: int,
                deterministic: bool, num_src: int, depth_percentiles: tuple[float, float] | None,
                margin: float | None, verbose: bool, say: Callable[[str], None]) -> SfmResult:
    paths = sfm_paths(out)
    result = SfmResult(out=out, num_images=len(names), num_registered=0, num_points=0, num_models=None)
    pycolmap = None
    if not (_model_complete(paths["sparse"]) and _model_complete(os.path.join(paths["undistorted"], "sparse"))):
        pycolmap = require_pycolmap()
        pycolmap.set_random_seed(seed)
        # COLMAP logs every step through glog; the stage lines below are the progress, and its errors
        # (an unreadable photo, no model) come back as this module's one-line errors, so only a fatal
        # one is shown without --verbose.
        pycolmap.logging.minloglevel = 0 if verbose else 3
    n_threads = -1 if threads is None else int(threads)
    sfm_threads = 1 if deterministic else n_threads
    os.makedirs(out, exist_ok=True)

    if _model_complete(paths["sparse"]):
        result.skipped_stages += ["features", "matching", "mapping"]
    else:
        if os.path.exists(paths["database"]):
            os.remove(paths["database"])  # left by an interrupted run: its content is unknown
        db = paths["database"] + ".tmp"
        if os.path.exists(db):
            os.remove(db)
        cameras = "one camera" if single_camera else "a camera per image"
        at_most = f", at most {max_size} px" if max_size else ""
        say(f"sfm: features of {len(names)} images ({camera_model}, {cameras}{at_most}) ...")
        t0 = time.perf_counter()
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = sfm_threads
        if max_size:
            extraction.max_image_size = int(max_size)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        pycolmap.extract_features(db, images_dir, image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        result.seconds["features"] = time.perf_counter() - t0
        read = _images_with_features(pycolmap, db)
        if read < 2:
            raise MochaInputError(f"{images_dir}: COLMAP read features from {read} of {len(names)} photos, structure "
                                  "from motion needs 2 (corrupt or unsupported image files?)")
        say(f"sfm: features      {result.seconds['features']:7.1f} s")

        t0 = time.perf_counter()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = sfm_threads
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(overlap)
            pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                      device=pycolmap.Device.cpu)
        result.seconds["matching"] = time.perf_counter() - t0
        say(f"sfm: matching      {result.seconds['matching']:7.1f} s ({matcher})")

        t0 = time.perf_counter()
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = sfm_threads
        options.mapper.num_threads = sfm_threads
        options.random_seed = seed
        options.mapper.random_seed = seed
        registered = [0]

        def next_image() -> None:
            registered[0] += 1
            if registered[0] % 10 == 0:
                say(f"sfm: mapping       {registered[0]} image registrations ...")

        mapping_dir = os.path.join(out, ".mapping.tmp")
        shutil.rmtree(mapping_dir, ignore_errors=True)
        os.makedirs(mapping_dir)
        try:
            models = pycolmap.incremental_mapping(db, images_dir, mapping_dir, options=options,
                                                  next_image_callback=next_image)
            if not models:
                raise MochaInputError(f"{images_dir}: structure from motion registered no image (too little "
                                      "overlap or texture between the photos?)")
            best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
            left_out = len(names) - best.num_reg_images()
            if left_out:
                best = _retry_unregistered(pycolmap, db, images_dir, best, options, out, seed)
                say(f"sfm: retry         {left_out - (len(names) - best.num_reg_images())} of the {left_out} "
                    "unregistered images registered with looser pose thresholds")
            if best.num_reg_images() < 2:
                raise MochaInputError(f"{images_dir}: structure from motion registered {best.num_reg_images()} of "
                                      f"{len(names)} images (too little overlap or texture?)")
            with atomic_folder(paths["sparse"]) as tmp:
                best.write(tmp)
            result.num_models = len(models)
        finally:
            shutil.rmtree(mapping_dir, ignore_errors=True)
        os.replace(db, paths["database"])
        result.seconds["mapping"] = time.perf_counter() - t0
        say(f"sfm: mapping       {result.seconds['mapping']:7.1f} s, {best.num_reg_images()} of {len(names)} images "
            f"registered, {best.num_points3D()} points (largest of {len(models)} models)")

    undistorted_sparse = os.path.join(paths["undistorted"], "sparse")
    if _model_complete(undistorted_sparse):
        result.skipped_stages.append("undistortion")
    else:
        t0 = time.perf_counter()
        with atomic_folder(paths["undistorted"]) as tmp:
            pycolmap.undistort_images(tmp, paths["sparse"], images_dir, num_threads=n_threads)
        result.seconds["undistortion"] = time.perf_counter() - t0
        say(f"sfm: undistortion  {result.seconds['undistortion']:7.1f} s")

    sparse = read_colmap_model(undistorted_sparse)
    result.num_registered, result.num_points = len(sparse.images), len(sparse.points)
    if os.path.isdir(paths["scan"]):
        result.skipped_stages.append("import")
    else:
        t0 = time.perf_counter()
        result.scan = import_colmap(undistorted_sparse, os.path.join(paths["undistorted"], "images"), paths["scan"],
                                    max_size=max_size, num_src=num_src, depth_percentiles=depth_percentiles,
                                    margin=margin)
        result.seconds["import"] = time.perf_counter() - t0
        say(f"sfm: import        {result.seconds['import']:7.1f} s, {len(result.scan.views)} views -> {paths['scan']}")
        for name, why in result.scan.skipped:
            say(f"warning: {name} left out of the scan: {why}")
    return result
