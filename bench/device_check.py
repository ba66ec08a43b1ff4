"""One run that exercises every CUDA path of the project once, with timings and peak memory, and
writes one JSON report (issue 18), section by section, so that a run cut short still leaves every
figure it finished.

    python3 bench/device_check.py [--device cuda|cpu] [--tiny] --out DIR [--shared DIR] [--synth DIR]
                                  [--only SECTION ...] [--deadline-scale F] [--deadline SECTION=SECONDS ...]
    python3 bench/device_check.py --prepare-carry DIR     (what tools/prepare_device_carry.sh runs)

Run it from the repository root with the repository importable (``PYTHONPATH=.`` or the project
installed). The GPU machine reaches no package registry and has torch but neither plyfile, open3d
nor trimesh: ``tools/prepare_device_carry.sh`` puts everything the check reads there into
``.device_carry/check`` (the fixtures, a few DTU cameras and images, the cones pair, tiny
``mocha synth`` scans, the 640x512 training scan of the training timings as ``synth_train.tar.xz``
and a plyfile wheel), and the check imports nothing that needs open3d or trimesh. The exact command
is in ``docs/BENCHMARKS.md`` ("Device check").

Sections, in this order; each one runs even when an earlier one failed or overran, and its entry in
the report holds ``ok`` (true, false, or null with a ``reason`` where it does not apply),
``seconds``, ``cpu_seconds``, ``deadline_s``, ``error`` (the exception, when it raised or overran;
``traceback`` or, for an overrun, ``stopped_in``: where it was stopped), ``figures_so_far`` (what a
failed section had measured) and its figures:

* ``stereo_fixture``, ``igev_mvs_fixture``: the official MoCha-Stereo V1.1 and IGEV-MVS fixtures
  (``mocha_mvs.testing.fixtures``, the same code and tolerances as the fixture tests) run on the
  device, once with TF32 off and once with it on. ``ok`` asks every stage of the TF32-off run to be
  within the fixtures' float32 tolerances; the TF32-on run is reported (its worst stage over its
  tolerance), not judged, since TF32 keeps 10 mantissa bits and the tolerances are float32 ones.
* ``precision_probe``: under float16 and bfloat16 autocast on the device, the camera maths, the
  warps (MVS at 1600x1152, stereo at 1248x384) and the lookup correlations are bit for bit the
  float32 ones, and the bundled models' estimates stay within ``tests/test_precision.py``'s bounds of
  their float32 estimates (``mocha_mvs.testing.precision``).
* ``fusion``: ``fuse_scan`` of an analytic scan on the device against the CPU: float64 gives the same
  points (same pixels, xyz within 2e-4 mm), float32 differs in at most 0.2 % of the pixels of a view
  (the bounds of ``tests/test_fusion.py``'s comparisons with the numpy reference).
* ``train_resume_mvs``, ``train_resume_stereo``: ``mocha train`` in mixed precision (float16 with the
  GradScaler on CUDA, bfloat16 on the CPU) for 3 steps on tiny synthetic scans, then the same run
  resumed from its step-1 checkpoint: the resumed steps' losses and learning rates must be the
  uninterrupted run's (relative 1e-5, as ``tests/test_train_engine.py``), and so must the GradScaler's
  scale. On CUDA only the first resumed step is judged on its loss: later steps follow a backward
  pass whose ``grid_sample``/``interpolate`` gradients are accumulated with atomics, so they are
  reported, not judged.
* The timings, sized as the published figures they are to be read beside (:func:`timing_plan` lists
  them; H x W throughout, keys ``H<h>xW<w>``). Each forward timing is the median of 5 runs after one
  warm-up, ``torch.cuda.synchronize`` around each, inside ``mocha_mvs.device.cudnn_benchmark`` (as
  ``mocha mvs``), with ``torch.cuda.max_memory_allocated`` and ``max_memory_reserved`` over the timed
  runs (the cache emptied before each warm-up, weights included), in fp32, bf16 and fp16 autocast.
  fp32 is PyTorch's default float32, as ``mocha mvs --precision fp32`` and the published codes run it
  (on Ampere and later GPUs cuDNN convolutions in TF32, matmuls in float32; the flags in force are in
  each entry); the TF32-off accuracy is the fixture sections' business.

  - ``timing_stereo``: MoCha-Stereo V1.1 (``official_v1_1``) at 544x960 (Scene Flow's 540x960 padded
    to /32) with 1, 4, 8 and 16 iterations: the paper's iteration-count table (0.19, 0.22, 0.26,
    0.34 s on an A6000).
  - ``timing_mvs``: one depth map, 5 views (view 23 of scan 24 and its best sources, K scaled from
    1600x1200, seeded random images), 32 iterations (IGEV-MVS's test setting), the ``igev_mvs`` and
    ``mocha_mvs`` configurations, at 832x1152 (the size of the same-GPU efficiency table of
    MVSMamba's Tab. 1, ``../shared/specs/mvs_codebases_and_dtu.md`` §2.1) and 1152x1600 (DTU's test
    size, IGEV-MVS's resize of 1200x1600).
  - ``timing_fusion``: ``fuse_scan`` (torch path, on the device) of 49 views at 1152x1600, the
    analytic scan of ``bench/fusion_speed.py`` on the real DTU cameras, made inside the section
    (``make_scan_s``; ~1.2 s a view on a loaded dev-2c core, ~700 MB written), then warm: one
    untimed run, then the median of 3, each opening the inputs afresh (the files in the page cache),
    points in memory.
  - ``timing_train_mvs``, ``timing_train_stereo``: 20 steps of ``mocha train`` (precision ``mixed``,
    batch 2, 22 training iterations, ``deterministic`` off) on 512x640 crops of one 640x512 synthetic
    scan (5 views, 5 stereo pairs, unpacked from the carry's ``synth_train.tar.xz``): MoCha-MVS
    (``configs/mvs/dtu.yaml``, 5 views) and MoCha-Stereo V1.1 (``official_v1_1``, 192 px). Reported
    from ``metrics.jsonl``: each step's ``step_s`` (forward, backward and update, synchronised),
    ``data_s``, ``skipped`` and the run's ``skipped_steps``, their medians, and the peak memory.

Deadlines. Every section runs under a time limit (:data:`DEADLINES`, seconds, one for ``--tiny`` and
one for full size; ``--deadline-scale F`` multiplies them all, ``--deadline SECTION=SECONDS`` sets
one): ``SIGALRM`` (``signal.setitimer``) raises :class:`DeadlineExceeded` in the main thread, the
section is recorded as failed with ``error`` "deadline of N s exceeded" and what it had measured,
and the run goes on with the next section. Its limits: Python runs a signal handler between
bytecodes of the main thread, so the deadline stops Python-level loops and the time between torch
ops (a forward of many kernels, a training loop, a data loader's wait), but not one long C call
(a single huge kernel, a ``torch.cuda.synchronize`` on a hung GPU, a blocking read of a dead
file system): those are stopped only when they return, and a hung GPU only by the device tool's own
``timeout_s``. The exception unwinds through ``with`` and ``finally`` blocks (temporary folders are
removed, the trainer restores its switches), but a section stopped inside a ``finally`` of its own
may leave that cleanup half done. Only on POSIX, from the main thread; elsewhere the sections run
without a limit (``deadline_enforced`` false in the report).

Budget of the full run on one H100 (the device tool lends one GPU for about 15 minutes in all,
start-up included; the check must take <= 6 minutes). Not measured yet: no GPU was lent to the
session that wrote it; the expected figures are estimates from the CPU work and the papers' times.

    section              deadline   expected   what dominates
    stereo_fixture          20 s      ~8 s     CUDA start-up, the recipe weights of the 97 M-parameter net
    igev_mvs_fixture        15 s      ~4 s     4 forwards at 128x160
    precision_probe         20 s      ~6 s     the warps at 1600x1152 (W x H)
    fusion                  25 s     ~10 s     the CPU side: 10 views at 800x576 (W x H), float64 and float32
    train_resume_mvs        15 s      ~6 s     trainer start-up, 5 steps, 5 checkpoints
    train_resume_stereo     15 s      ~6 s     the same
    timing_stereo           40 s     ~30 s     3 precisions x 4 iteration counts x 6 forwards at 544x960
    timing_mvs              70 s     ~50 s     2 sizes x 2 configs x 3 precisions x 6 forwards of 32 iterations
    timing_fusion           45 s     ~35 s     making the 49 views (~30 s), 4 fusions
    timing_train_mvs        30 s     ~20 s     20 steps, their batches read in between (data_s), the checkpoint
    timing_train_stereo     35 s     ~25 s     building the net, 20 steps, the 0.5 GB checkpoint
    sum                    330 s    ~200 s     + ~10 s of imports and CUDA start-up before the first section

Each timing section measures its most comparable figure first (the smaller MVS size, fp32), so a
deadline cuts the least needed ones; ``--only`` and ``--deadline-scale`` rerun what was cut.

The report ``DIR/device_check.json`` is written atomically after every section (and after every
timed configuration within the timing sections): ``complete`` false, ``ok`` null, the
``sections_pending`` still to run and the ``running`` section's ``figures_so_far``, until the last
write, which has ``complete`` true, ``ok`` and the totals (wall and CPU time of the whole run, the
peak RSS). It also holds the machine: torch, CUDA, cuDNN, the GPU's name, capability, total memory
and multiprocessors, the TF32 defaults, the CPU's model and ISA flags (``cpu_isa``: avx2,
avx512f, avx512_bf16, amx_bf16, amx_tile, ... from ``/proc/cpuinfo``, booleans), the ISA ATen
dispatches to (``torch.backends.cpu.get_cpu_capability``) and oneDNN's version and bf16/fp16
support. Its ``ok`` is false, and the exit status 1, when any section's ``ok`` is false. Bad
arguments exit 2 with one line.

``--tiny`` shrinks every size so that the CPU run takes about a minute (CI runs ``--device cpu
--tiny`` in ``tests/test_device_check.py``): the tiny CPU configurations instead of the official
ones, 32x64 to 64x128 (H x W) inputs, 1 to 4 iterations, one warm-up and one timed run, the warps at
1/4 of full size, a 5-view fusion at 112x160 and 3 training steps on the tiny scans (the probe's
networks keep their 64x96, where its bounds were measured); the stereo timings in fp32 only (half
precision is emulated on a CPU without bf16/fp16 oneDNN kernels, ~2 s a tiny stereo forward; the MVS
twin runs all three). Its fixture sections compare a tiny seeded model on the device with its own
float32 CPU run instead of the recorded fixtures (which ``tests/test_stereo_fixture.py`` and
``tests/test_mvs_igev_fixture.py`` check on the CPU), so the same device, TF32 and comparison code
runs. The tiny scans are made (or found) once, when the first section that needs them starts.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import gc
import importlib.metadata
import json
import os
import platform
import re
import resource
import shutil
import signal
import statistics
import sys
import tarfile
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePath

import numpy as np
import torch

from mocha_mvs.device import autocast_context, cudnn_benchmark, resolve_device
from mocha_mvs.errors import MochaError, MochaInputError

ROOT = Path(__file__).resolve().parents[1]
CARRY = ROOT / ".device_carry" / "check"
REPORT = "device_check.json"
FORMAT = "mocha-device-check/2"
SECTIONS = ("stereo_fixture", "igev_mvs_fixture", "precision_probe", "fusion", "train_resume_mvs",
            "train_resume_stereo", "timing_stereo", "timing_mvs", "timing_fusion", "timing_train_mvs",
            "timing_train_stereo")
# Seconds a section may take: (--tiny, full size). The full column is the H100 budget of the module
# docstring (330 s in all); the tiny one only catches a hang, on a loaded 2-core CI machine.
DEADLINES = {"stereo_fixture": (120, 20), "igev_mvs_fixture": (120, 15), "precision_probe": (180, 20),
             "fusion": (120, 25), "train_resume_mvs": (180, 15), "train_resume_stereo": (180, 15),
             "timing_stereo": (120, 40), "timing_mvs": (120, 70), "timing_fusion": (120, 45),
             "timing_train_mvs": (180, 30), "timing_train_stereo": (180, 35)}

# What the check reads from ../shared, relative to it; --prepare-carry copies these (and the views
# of the probe's rig, read from pair.txt) and nothing else.
SHARED_FILES = ("reference/random_weights.py", "reference/mocha_stereo/keys_v1_1.tsv",
                "reference/mocha_stereo/fixture_v1_1.npz", "reference/igev_mvs/keys.tsv",
                "reference/igev_mvs/fixture.json", "reference/igev_mvs/fixture.npz", "data/dtu_scan24/pair.txt",
                "data/middlebury_v2_4pairs/cones/im2.png", "data/middlebury_v2_4pairs/cones/im6.png",
                "data/middlebury_v2_4pairs/cones/disp2.png")
SHARED_DIRS = ("data/dtu_scan24/cams_full",)
DTU = "data/dtu_scan24"
CONES = "data/middlebury_v2_4pairs/cones"
# The training sections' tiny data: tests/test_train_engine.py's instant scans, light 3 only.
SYNTH = {"num_scans": 2, "size": (64, 32), "num_views": 8, "seed": 0, "lights": [3]}
# The training timings' scan (W x H as mocha synth): 512x640 crops of it are whole frames. One scan,
# 5 views (a reference and IGEV-MVS's 4 sources) and their 5 stereo pairs: 6.7 MiB packed.
TRAIN_SYNTH = {"num_scans": 1, "size": (640, 512), "num_views": 5, "seed": 0, "lights": [3]}
TRAIN_ARCHIVE = "synth_train.tar.xz"
STEREO_FILES = ("im0.png", "im1.png", "disp0GT.pfm")  # what data.kind synthetic reads of a pair
TRAIN_LOSS_RTOL = 1e-5  # tests/test_train_engine.py's resume comparison
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx_vnni", "avx512f", "avx512bw", "avx512vl",
             "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8", "amx_fp16")


def timing_plan(tiny: bool) -> dict[str, dict]:
    """What each timing section runs, full size or ``--tiny``: sizes (H, W), views, iterations,
    configurations, precisions, warm-up and timed runs, training steps and overrides. Cheap (no torch
    work), so that the full plan is checked where it cannot run."""
    if tiny:
        # Half precision on a CPU without bf16/fp16 oneDNN kernels (AVX2) is emulated, ~2 s a tiny stereo
        # forward: the stereo twin runs fp32 only, the MVS one (the same timing code) all three.
        runs = {"warmup": 1, "repeats": 1}
        mvs = {"sizes": [(32, 64), (64, 64)], "views": 3, "iters": 2, "configs": ["tiny_cpu"],
               "precisions": ["fp32", "bf16", "fp16"]}
        stereo = {"size": (32, 64), "iters": [1, 2], "config": "tiny_cpu", "precisions": ["fp32"]}
        fusion = {"views": 5, "size": (112, 160), "modes": ["dynamic"], "warmup": 1, "repeats": 1}
    else:
        runs = {"warmup": 1, "repeats": 5}
        mvs = {"sizes": [(832, 1152), (1152, 1600)], "views": 5, "iters": 32, "configs": ["igev_mvs", "mocha_mvs"],
               "precisions": ["fp32", "bf16", "fp16"]}
        stereo = {"size": (544, 960), "iters": [1, 4, 8, 16], "config": "official_v1_1",
                  "precisions": ["fp32", "bf16", "fp16"]}
        fusion = {"views": 49, "size": (1152, 1600), "modes": ["dynamic"], "warmup": 1, "repeats": 3}
    return {"timing_mvs": {**mvs, **runs}, "timing_stereo": {**stereo, **runs},
            "timing_fusion": fusion,
            "timing_train_mvs": _train_plan("mvs", tiny), "timing_train_stereo": _train_plan("stereo", tiny)}


def _train_plan(head: str, tiny: bool) -> dict:
    steps = 3 if tiny else 20
    common = [f"steps={steps}", "val_every=0", "val_at_start=false", f"ckpt_every={steps}", "keep_last=1",
              "precision=mixed", "deterministic=false", "progress=false", "tensorboard=false", "image_every=0",
              "data.num_workers=0", "data.train_scans=[1]", "data.val_scans=[1]"]
    if head == "mvs":
        if tiny:
            crop, config, extra = (32, 64), "configs/instant/mvs.yaml", []
        else:
            # The DTU recipe (5 views, batch 2, 22 iterations) on the synthetic layout (Cameras/ at the
            # image size, depth maps at the image size).
            crop, config = (512, 640), "configs/mvs/dtu.yaml"
            extra = ["threads=0", "batch_size=2", "train_iters=22", "data.layout.cam_dir=Cameras",
                     "data.layout.intrinsics_scale=1.0", "data.layout.depth_transform=none"]
        overrides = [*common, *extra, "data.lights=[3]", "data.val_lights=[3]", f"data.crop=[{crop[0]},{crop[1]}]"]
    else:
        if tiny:
            crop, extra = (32, 32), []
        else:
            # No full stereo training config ships: the official V1.1 network with the instant config's
            # synthetic data, MoCha-Stereo's training iterations, lr and eraser.
            crop = (512, 640)
            extra = ["threads=0", f"model_config={ROOT / 'configs' / 'stereo' / 'official_v1_1.yaml'}",
                     "model.max_disp=192", "model.remp=true", "model.iters=16", "max_disp=192", "batch_size=2",
                     "train_iters=22", "optim.lr=0.0002", "data.augment.eraser_size=[50,100]"]
        config = "configs/instant/stereo.yaml"
        overrides = [*common, *extra, f"data.augment.crop=[{crop[0]},{crop[1]}]"]
    return {"config": config, "steps": steps, "crop": crop, "overrides": overrides,
            "scans": "tiny" if tiny else "train"}


def deadlines(tiny: bool, scale: float = 1.0, given: dict[str, float] | None = None) -> dict[str, float]:
    """Each section's limit in seconds: :data:`DEADLINES` times ``scale``, then ``given`` as is."""
    out = {name: round(limits[0 if tiny else 1] * scale, 3) for name, limits in DEADLINES.items()}
    out.update(given or {})
    return out


class DeadlineExceeded(BaseException):
    """A section overran its deadline. A BaseException, as KeyboardInterrupt: the sections' own
    ``except Exception`` handlers (the trainer's, torch's) must not swallow it."""

    def __init__(self, seconds: float):
        super().__init__(f"deadline of {seconds:g} s exceeded")
        self.seconds = seconds


def can_enforce_deadlines() -> bool:
    return hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def deadline(seconds: float | None):
    """Raise :class:`DeadlineExceeded` in the block once ``seconds`` have passed (see the module
    docstring for what this can and cannot stop). No limit for None or where it cannot be enforced."""
    if seconds is None or not can_enforce_deadlines():
        yield
        return
    armed = True

    def on_alarm(signum, frame):
        if armed:  # the block may have ended between the timer's expiry and its cancellation below
            raise DeadlineExceeded(seconds)

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        armed = False
        try:
            signal.setitimer(signal.ITIMER_REAL, 0)
        finally:
            signal.signal(signal.SIGALRM, previous)


@dataclass
class Context:
    device: torch.device
    tiny: bool
    shared: Path
    work: Path  # the run's temporary folder: scans made or unpacked on first need, per-section scratch
    synth: Path | None = None  # tiny scans given (--synth) or carried; None: render on first need
    figures: dict = field(default_factory=dict)  # the running section's figures, kept if it fails
    save: Callable[[], None] = lambda: None  # rewrite the report with figures (between timed configs)
    _scans: dict = field(default_factory=dict)

    @property
    def cuda(self) -> bool:
        return self.device.type == "cuda"

    @property
    def reference(self) -> Path:
        return self.shared / "reference"

    def scans(self, kind: str) -> Path:
        """The ``tiny`` (:data:`SYNTH`) or ``train`` (:data:`TRAIN_SYNTH`) scans, made once, on first need:
        found (``--synth``, the carry), unpacked (the carry's archive) or rendered (needs open3d). A
        failure is remembered, so the sections after the first that needed them fail at once."""
        if kind not in self._scans:
            try:
                self._scans[kind] = self._make_scans(kind)
            except Exception as e:
                self._scans[kind] = RuntimeError(f"making the {kind} scans failed: {type(e).__name__}: {e}")
                raise
        got = self._scans[kind]
        if isinstance(got, Exception):
            raise got
        return got

    def _make_scans(self, kind: str) -> Path:
        if kind == "tiny":
            if self.synth is not None:
                return self.synth
            if (CARRY / "synth_tiny" / "Cameras" / "pair.txt").is_file():
                return (CARRY / "synth_tiny").resolve()
            make_synth(self.work / "synth_tiny")
            return self.work / "synth_tiny"
        if kind != "train":
            raise ValueError(f"unknown scans {kind!r}")
        folder = self.work / "synth_train"
        if (CARRY / TRAIN_ARCHIVE).is_file():
            unpack_scans(CARRY / TRAIN_ARCHIVE, folder)
        else:
            make_synth(folder, TRAIN_SYNTH)
        return folder


# ------------------------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def tf32(enabled: bool):
    """TF32 for CUDA matmuls and cuDNN convolutions on or off inside the block (no effect on the CPU)."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


@contextlib.contextmanager
def restored_torch_state():
    """The trainer sets process-wide switches (deterministic algorithms, cuDNN benchmark, threads);
    put them back so that a later section measures the defaults."""
    state = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
             torch.backends.cudnn.benchmark, torch.get_num_threads(), os.environ.get("CUBLAS_WORKSPACE_CONFIG"))
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(state[0], warn_only=state[1])
        torch.backends.cudnn.benchmark = state[2]
        torch.set_num_threads(state[3])
        if state[4] is None:
            os.environ.pop("CUBLAS_WORKSPACE_CONFIG", None)
        else:
            os.environ["CUBLAS_WORKSPACE_CONFIG"] = state[4]


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def clean(value):
    """JSON-safe: non-finite floats as strings (JSON has no NaN), tuples as lists, numpy scalars as numbers."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return str(value)
    return value


def size_key(h: int, w: int) -> str:
    return f"H{h}xW{w}"


def machine(device: torch.device) -> dict:
    info = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "cuda_runtime": torch.version.cuda, "device": str(device), "threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(), "platform": platform.platform(), "cpu_model": _cpu_model(),
            "cpu_isa": cpu_isa(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "onednn": _onednn(),
            "tf32_defaults": {"matmul": torch.backends.cuda.matmul.allow_tf32,
                              "cudnn": torch.backends.cudnn.allow_tf32},
            "plyfile": _version("plyfile")}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info.update(name=props.name, capability=f"{props.major}.{props.minor}", total_memory_bytes=props.total_memory,
                    memory_gib=round(props.total_memory / 2**30, 2), multiprocessors=props.multi_processor_count,
                    cudnn=torch.backends.cudnn.version())
    else:
        info["name"] = info["cpu_model"]
    return info


def cpu_isa(cpuinfo: str = "/proc/cpuinfo") -> dict:
    """``{"source", "flags": {name: bool}}`` for :data:`ISA_FLAGS`, from the first ``flags`` line of
    ``cpuinfo`` (x86 Linux); ``flags`` empty, and ``source`` saying why, where there is none."""
    try:
        with open(cpuinfo) as f:
            line = next((ln for ln in f if ln.startswith("flags")), None)
    except OSError as e:
        return {"source": f"unavailable: {e}", "flags": {}}
    if line is None:
        return {"source": f"unavailable: no flags line in {cpuinfo}", "flags": {}}
    present = set(line.split(":", 1)[1].split())
    return {"source": cpuinfo, "flags": {name: name in present for name in ISA_FLAGS}}


def _onednn() -> dict:
    """oneDNN as torch was built with it: version (from the build configuration) and whether its bf16
    and fp16 kernels run on this CPU (private torch calls: None where this torch lacks them)."""
    found = re.search(r"(?:MKL-DNN|oneDNN)\D*v?(\d+(?:\.\d+)+)", torch.__config__.show())
    out = {"available": torch.backends.mkldnn.is_available(), "version": found.group(1) if found else None}
    for key, name in (("bf16_supported", "_is_mkldnn_bf16_supported"), ("fp16_supported", "_is_mkldnn_fp16_supported")):
        try:
            out[key] = bool(getattr(torch.ops.mkldnn, name)())
        except (AttributeError, RuntimeError):
            out[key] = None
    return out


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _cpu_model() -> str:
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


# ---------------------------------------------------------------------------------- fixture sections


def _summary(errors: dict[str, tuple[float, float]]) -> dict:
    """Stage errors ``name -> (max |diff|, tolerance)`` -> what the report keeps of them."""
    ratio = {k: d / t if np.isfinite(d) and t > 0 else float("inf") for k, (d, t) in errors.items()}
    worst = max(ratio, key=ratio.get)
    return {"within_tolerance": all(d <= t for d, t in errors.values()), "stages": len(errors),
            "worst_stage": worst, "worst_error": errors[worst][0], "worst_tolerance": errors[worst][1],
            "over_tolerance": {k: d for k, (d, t) in errors.items() if not d <= t}}


def stereo_fixture(ctx: Context) -> dict:
    from mocha_mvs.testing import fixtures

    if ctx.tiny:
        from mocha_mvs.config import load_config
        from mocha_mvs.stereo import MochaStereo, StereoConfig

        torch.manual_seed(0)
        model = MochaStereo(load_config(StereoConfig, ROOT / "configs" / "stereo" / "tiny_cpu.yaml")).eval()
        g = torch.Generator().manual_seed(0)
        left, right = (torch.rand(1, 3, 64, 128, generator=g) * 255 for _ in range(2))
        reference = fixtures.run_stereo(copy.deepcopy(model), left, right)
        what = "tiny: configs/stereo/tiny_cpu.yaml (seed 0) at 128x64 against its own float32 CPU run"
    else:
        _, model = fixtures.stereo_model(ctx.reference, "v1_1")
        reference = fixtures.stereo_fixture(ctx.reference, "v1_1")
        left, right = fixtures.stereo_inputs(reference)
        what = "reference/mocha_stereo V1.1 (recipe weights, cones 128x256, iters 4 and 1)"
    model.to(ctx.device)
    runs = {}
    for on in (False, True):
        with tf32(on):
            ours = fixtures.run_stereo(model, left.to(ctx.device), right.to(ctx.device))
        keys = [k for k in fixtures.STEREO_TOLERANCES if k in reference]
        if "final" not in keys:
            raise RuntimeError("the stereo reference has no 'final' stage to compare")
        errors = {k: (fixtures.stage_error(ours, reference, k), fixtures.STEREO_TOLERANCES[k]) for k in keys}
        runs["tf32_on" if on else "tf32_off"] = _summary(errors)
    return {"ok": runs["tf32_off"]["within_tolerance"], "reference": what, "runs": runs}


def igev_mvs_fixture(ctx: Context) -> dict:
    from mocha_mvs.testing import fixtures

    if ctx.tiny:
        from mocha_mvs.config import load_config
        from mocha_mvs.mvs import MochaMVS, MVSConfig
        from mocha_mvs.testing.precision import Rig, mvs_batch

        torch.manual_seed(0)
        model = MochaMVS(load_config(MVSConfig, ROOT / "configs" / "mvs" / "tiny_cpu.yaml")).eval()
        batch = mvs_batch(Rig(ctx.shared / DTU), ctx.shared / DTU)
        inputs = tuple(batch[k] for k in ("images", "intrinsics", "cam_T_world", "depth_min", "depth_max"))
        iters, meta = 2, None
        cpu_model = copy.deepcopy(model)
        reference = {k: v.detach().double().numpy() for k, v in _igev_stages(cpu_model, inputs, iters).items()}
        what = "tiny: configs/mvs/tiny_cpu.yaml (seed 0), the DTU rig at 96x64, against its own float32 CPU run"
    else:
        _, model = fixtures.igev_model(fixtures.official_state(ctx.reference, "igev_mvs/keys.tsv"), True)
        reference, meta = fixtures.igev_fixture(ctx.reference)
        inputs, iters = fixtures.igev_inputs(reference), 4
        what = "reference/igev_mvs, timm >= 0.6 network (recipe weights, 5 DTU views 128x160, iters 4 and 1)"
    model.to(ctx.device)
    inputs = tuple(t.to(ctx.device) for t in inputs)
    runs = {}
    for on in (False, True):
        with tf32(on):
            stages = _igev_stages(model, inputs, iters)
        errors = fixtures.igev_stage_errors(stages, reference, meta)
        if f"out_iters{iters}/depth" not in errors:
            raise RuntimeError("the IGEV-MVS reference has no output depth to compare")
        runs["tf32_on" if on else "tf32_off"] = _summary(errors)
    return {"ok": runs["tf32_off"]["within_tolerance"], "reference": what, "runs": runs}


def _igev_stages(model, inputs: tuple, iters: int) -> dict[str, torch.Tensor]:
    """The fixture's two calls: every stage of ``iters`` iterations and the 1-iteration output."""
    from mocha_mvs.testing.fixtures import run_igev

    stages, _ = run_igev(model, inputs, iters)
    once, _ = run_igev(model, inputs, 1, record=False)
    return {**stages, **once}


# ----------------------------------------------------------------------------------- precision probe


def _not_equal(ref: dict, got: dict) -> list[str]:
    """Names of the values that are not float32, not finite or not bit for bit the reference's."""
    return [name for name, value in ref.items()
            if not (got[name].dtype == torch.float32 and torch.isfinite(got[name]).all()
                    and torch.equal(got[name], value))]


def precision_probe(ctx: Context) -> dict:
    from mocha_mvs.api import load_model
    from mocha_mvs.testing import precision as P

    dtu = ctx.shared / DTU
    rig = P.Rig(dtu, ctx.device)
    scale = 4 if ctx.tiny else 1
    mvs, stereo = load_model("mvs-tiny-synth", device=ctx.device), load_model("stereo-tiny-synth", device=ctx.device)
    mb, sb = P.mvs_batch(rig, dtu), P.stereo_batch(ctx.shared / CONES, ctx.device)
    mvs_inputs = (mb["images"], mb["intrinsics"], mb["cam_T_world"], mb["depth_min"], mb["depth_max"])
    out, ok = {"warp_size_divisor": scale}, True
    with tf32(False), torch.no_grad():
        depth_fp32 = mvs(*mvs_inputs).depth
        disp_fp32 = stereo(sb["left"], sb["right"]).estimate
        for name, dtype in (("fp16", torch.float16), ("bf16", torch.bfloat16)):
            res = {}
            ref = P.camera_maths(rig)
            with autocast_context(name, ctx.device):
                got = P.camera_maths(rig)
            res["camera_maths_not_equal"] = _not_equal(ref, got)
            ref = P.warps(rig, dtype, reference=True, scale=scale)
            with autocast_context(name, ctx.device):
                got = P.warps(rig, dtype, reference=False, scale=scale)
            res["warps_not_equal"] = _not_equal(ref, got)
            ref = dict(enumerate(P.lookups(rig, dtype, reference=True)))
            with autocast_context(name, ctx.device):
                got = dict(enumerate(P.lookups(rig, dtype, reference=False)))
            res["lookups_not_equal"] = [f"lookup {i}" for i in _not_equal(ref, got)]
            with autocast_context(name, ctx.device):
                depth, disp = mvs(*mvs_inputs).depth, stereo(sb["left"], sb["right"]).estimate
            res["mvs_depth_mm"] = {**P.error_stats(depth, depth_fp32), "bounds": P.MVS_DEPTH_MM[dtype],
                                   "finite": bool(torch.isfinite(depth).all())}
            res["stereo_disp_px"] = {**P.error_stats(disp, disp_fp32), "bounds": P.STEREO_DISP_PX[dtype],
                                     "finite": bool(torch.isfinite(disp).all())}
            for key in ("mvs_depth_mm", "stereo_disp_px"):
                res[key]["within"] = res[key]["finite"] and P.within(res[key], res[key]["bounds"])
            res["ok"] = (not (res["camera_maths_not_equal"] or res["warps_not_equal"] or res["lookups_not_equal"])
                         and res["mvs_depth_mm"]["within"] and res["stereo_disp_px"]["within"])
            ok = ok and res["ok"]
            out[name] = res
    return {"ok": ok, **out}


# -------------------------------------------------------------------------------------------- fusion


def fusion(ctx: Context) -> dict:
    import fusion_speed

    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import fuse_scan
    from mocha_mvs.fusion.inputs import open_inputs

    views, w, h = (5, 160, 112) if ctx.tiny else (10, 800, 576)
    out = {"views": views, "size": f"{w}x{h}", "mode": "dynamic"}
    with tempfile.TemporaryDirectory(prefix="device_check_fusion_") as tmp:
        root = Path(tmp)
        fusion_speed.make_scan(root, views, w, h, dtu=ctx.shared / DTU)
        inputs = open_inputs(root / "scan", root / "depths")
        for dtype in (torch.float64, torch.float32):
            clouds, seconds = [], []
            for where in ("cpu", ctx.device):  # on --device cpu the device run is a second CPU run
                t0 = time.perf_counter()
                # The torch path on both sides: the CUDA code and its CPU twin (the numba kernels are
                # CPU code, held to the same reference by tests/test_fusion.py).
                clouds.append(fuse_scan(inputs, FusionConfig(mode="dynamic"), device=where, dtype=dtype,
                                        backend="torch", keep_pixels=True))
                seconds.append(time.perf_counter() - t0)
            res = _compare_clouds(*clouds, exact=dtype == torch.float64, pixels=w * h)
            out[str(dtype).removeprefix("torch.")] = {**res, "cpu_s": seconds[0], "device_s": seconds[1]}
    ok = out["float64"]["ok"] and out["float32"]["ok"]
    return {"ok": ok, **out}


def _compare_clouds(cpu, dev, *, exact: bool, pixels: int) -> dict:
    """Per reference view, the pixels that pass on one side only; where both pass, the xyz difference.
    ``exact``: no pixel may differ and xyz within 2e-4 mm; otherwise at most 0.2 % of a view's pixels."""
    worst_frac, xyz_err, points = 0.0, 0.0, 0
    cpu_view, dev_view = cpu.view, dev.view
    for view in np.unique(cpu_view):
        a, b = cpu.pixel[cpu_view == view], dev.pixel[dev_view == view]
        worst_frac = max(worst_frac, np.setxor1d(a, b).size / pixels)
        both, ia, ib = np.intersect1d(a, b, return_indices=True)
        if both.size:
            xyz_a, xyz_b = cpu.xyz[cpu_view == view][ia], dev.xyz[dev_view == view][ib]
            xyz_err = max(xyz_err, float(np.abs(xyz_a.astype(np.float64) - xyz_b).max()))
        points += both.size
    ok = (worst_frac == 0 and xyz_err <= 2e-4) if exact else worst_frac <= 0.002
    return {"ok": bool(ok and len(cpu) > 0), "points_cpu": len(cpu), "points_device": len(dev),
            "points_both": points, "worst_view_differing_pixel_fraction": worst_frac,
            "max_xyz_diff_mm": xyz_err}


# ------------------------------------------------------------------------------------------- timings


def _tf32_flags() -> dict:
    return {"matmul": torch.backends.cuda.matmul.allow_tf32, "cudnn": torch.backends.cudnn.allow_tf32}


def _release(ctx: Context) -> None:
    gc.collect()  # a failed section's traceback frames may still hold its tensors
    if ctx.cuda:
        torch.cuda.empty_cache()


def _memory_start(ctx: Context) -> dict:
    """Reset the peak counters; what is allocated now (weights, inputs) is the baseline."""
    if not ctx.cuda:
        return {}
    synchronize(ctx.device)
    torch.cuda.reset_peak_memory_stats(ctx.device)
    return {"allocated_before_gib": torch.cuda.memory_allocated(ctx.device) / 2**30}


def _memory_peaks(ctx: Context) -> dict:
    if not ctx.cuda:
        return {"max_memory_allocated_gib": "n/a on the CPU (the process's peak RSS is in the report's machine entry)"}
    return {"max_memory_allocated_gib": torch.cuda.max_memory_allocated(ctx.device) / 2**30,
            "max_memory_reserved_gib": torch.cuda.max_memory_reserved(ctx.device) / 2**30}


def _timed(forward, ctx: Context, warmup: int, repeats: int) -> dict:
    """Median wall time of ``forward()`` after ``warmup`` calls (synchronised), and the peak memory of
    the timed calls; the cache is emptied first, so the reserved peak is this configuration's own."""
    _release(ctx)
    with torch.inference_mode():
        warm = []
        for _ in range(warmup):
            t0 = time.perf_counter()
            forward()
            synchronize(ctx.device)
            warm.append(time.perf_counter() - t0)
        memory = _memory_start(ctx)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = forward()
            synchronize(ctx.device)
            times.append(time.perf_counter() - t0)
        finite = bool(torch.isfinite(out.estimate).all())
    return {"median_s": statistics.median(times), "runs_s": [round(t, 5) for t in times],
            "warmup_s": [round(t, 5) for t in warm], "finite": finite, **memory, **_memory_peaks(ctx),
            "tf32": _tf32_flags()}


def _time_precisions(forward, ctx: Context, plan: dict, into: dict) -> None:
    """Time ``forward`` under each of the plan's precisions into ``into``, saving the report after each."""
    for precision in plan["precisions"]:
        with autocast_context(precision, ctx.device):
            into[precision] = _timed(forward, ctx, plan["warmup"], plan["repeats"])
        ctx.save()


def _all_finite(tree) -> bool:
    if isinstance(tree, dict):
        if "finite" in tree:
            return tree["finite"] is True
        return all(_all_finite(v) for v in tree.values())
    return True


def _mvs_inputs(ctx: Context, h: int, w: int, num_views: int) -> list[torch.Tensor]:
    from mocha_core.geometry import scale_intrinsics
    from mocha_mvs.io import read_cam, read_pair

    dtu = ctx.shared / DTU
    # View 23 of scan 24 and its best sources (bench/mvs_speed.py's depth map), K scaled from 1600x1200.
    views = [23] + read_pair(dtu / "pair.txt", num_views=49).sources_of(23)[:num_views - 1]
    cams = [read_cam(dtu / "cams_full" / f"{v:08d}_cam.txt") for v in views]
    K = scale_intrinsics(torch.as_tensor(np.stack([c.K for c in cams]), dtype=torch.float32), w / 1600, h / 1200,
                         pixel_center=False)
    T = torch.as_tensor(np.stack([c.cam_T_world for c in cams]), dtype=torch.float32)
    depth_min, depth_max = cams[0].depth_range()
    images = torch.rand(1, num_views, 3, h, w, generator=torch.Generator().manual_seed(0))
    return [t.to(ctx.device) for t in (images, K[None], T[None], torch.tensor([depth_min], dtype=torch.float64),
                                       torch.tensor([depth_max], dtype=torch.float64))]


def timing_mvs(ctx: Context) -> dict:
    from mocha_mvs.config import load_config
    from mocha_mvs.mvs import MochaMVS, MVSConfig

    plan = timing_plan(ctx.tiny)["timing_mvs"]
    out = ctx.figures
    out.update(views=plan["views"], iters=plan["iters"], warmup=plan["warmup"], repeats=plan["repeats"], sizes={})
    models = {}
    for name in plan["configs"]:
        torch.manual_seed(0)
        models[name] = MochaMVS(load_config(MVSConfig, ROOT / "configs" / "mvs" / f"{name}.yaml")).eval()
    with cudnn_benchmark(ctx.device) as benchmark:
        out["cudnn_benchmark"] = benchmark
        for h, w in plan["sizes"]:
            inputs = _mvs_inputs(ctx, h, w, plan["views"])
            entry = out["sizes"][size_key(h, w)] = {}
            for name, model in models.items():
                model.to(ctx.device)  # one model's weights on the device at a time, as in a published figure
                entry[name] = {}
                _time_precisions(lambda m=model, x=inputs: m(*x, iters=plan["iters"]), ctx, plan, entry[name])
                model.to("cpu")
            del inputs  # before the next size's inputs are made
    return {"ok": _all_finite(out["sizes"]), **out}


def timing_stereo(ctx: Context) -> dict:
    from mocha_mvs.config import load_config
    from mocha_mvs.stereo import MochaStereo, StereoConfig

    plan = timing_plan(ctx.tiny)["timing_stereo"]
    h, w = plan["size"]
    out = ctx.figures
    out.update(size=size_key(h, w), config=plan["config"], warmup=plan["warmup"], repeats=plan["repeats"], iters={})
    g = torch.Generator().manual_seed(0)
    left, right = (torch.rand(1, 3, h, w, generator=g).mul(255).to(ctx.device) for _ in range(2))
    torch.manual_seed(0)
    config = load_config(StereoConfig, ROOT / "configs" / "stereo" / f"{plan['config']}.yaml")
    model = MochaStereo(config).eval().to(ctx.device)
    with cudnn_benchmark(ctx.device) as benchmark:
        out["cudnn_benchmark"] = benchmark
        # Precision outside, iterations inside: a cut run keeps whole precisions.
        for precision in plan["precisions"]:
            for iters in plan["iters"]:
                with autocast_context(precision, ctx.device):
                    out["iters"].setdefault(str(iters), {})[precision] = _timed(
                        lambda it=iters: model(left, right, iters=it), ctx, plan["warmup"], plan["repeats"])
                ctx.save()
    return {"ok": _all_finite(out["iters"]), **out}


def timing_fusion(ctx: Context) -> dict:
    import fusion_speed

    from mocha_mvs.fusion.config import FusionConfig
    from mocha_mvs.fusion.fuse import fuse_scan
    from mocha_mvs.fusion.inputs import open_inputs

    plan = timing_plan(ctx.tiny)["timing_fusion"]
    h, w = plan["size"]
    out = ctx.figures
    out.update(views=plan["views"], size=size_key(h, w), backend="torch", warmup=plan["warmup"],
               repeats=plan["repeats"], modes={})
    with tempfile.TemporaryDirectory(prefix="timing_fusion_", dir=ctx.work) as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        fusion_speed.make_scan(root, plan["views"], w, h, dtu=ctx.shared / DTU)
        out["make_scan_s"] = round(time.perf_counter() - t0, 3)
        ctx.save()
        for mode in plan["modes"]:
            times, memory, points = [], {}, None
            for i in range(plan["warmup"] + plan["repeats"]):
                if i == plan["warmup"]:
                    _release(ctx)
                    memory = _memory_start(ctx)
                t0 = time.perf_counter()
                # As a second `mocha fuse` of the same scan: inputs opened afresh, files in the page cache.
                result = fuse_scan(open_inputs(root / "scan", root / "depths"), FusionConfig(mode=mode),
                                   device=ctx.device, backend="torch")
                synchronize(ctx.device)
                times.append(time.perf_counter() - t0)
                points = len(result)
                del result
            timed = times[plan["warmup"]:]
            out["modes"][mode] = {"median_s": statistics.median(timed), "runs_s": [round(t, 4) for t in timed],
                                  "warmup_s": [round(t, 4) for t in times[:plan["warmup"]]], "points": points,
                                  **memory, **_memory_peaks(ctx)}
            ctx.save()
    ok = all(m["points"] and m["points"] > 0 for m in out["modes"].values())
    return {"ok": ok, **out}


# ------------------------------------------------------------------------------------------ training


def _train_records(out_dir: Path) -> dict[int, dict]:
    with open(out_dir / "metrics.jsonl") as f:
        return {r["step"]: r for r in map(json.loads, f) if "loss" in r}


def _scaler_scale(checkpoint: Path):
    from mocha_mvs.engine.checkpoint import read_train_state

    state, _ = read_train_state(checkpoint)
    return (state.get("scaler") or {}).get("scale")


def train_resume(ctx: Context, head: str) -> dict:
    from mocha_mvs.engine.trainer import train

    config = str(ROOT / "configs" / "instant" / f"{head}.yaml")
    steps = 3
    common = [f"data.root={ctx.scans('tiny')}", f"steps={steps}", "ckpt_every=1", f"keep_last={steps}",
              "val_every=0", "precision=mixed", f"device={ctx.device}", "deterministic=true", "progress=false",
              "tensorboard=false", "image_every=0"]
    common += ["data.lights=[3]", "data.val_lights=[3]"] if head == "mvs" else ["data.augment.crop=[32,32]"]
    with tempfile.TemporaryDirectory(prefix=f"train_resume_{head}_", dir=ctx.work) as tmp, restored_torch_state():
        whole, resumed = Path(tmp) / "whole", Path(tmp) / "resumed"
        train(config, [*common, f"out_dir={whole}"])
        train(config, [*common, f"out_dir={resumed}"], resume=str(whole / "checkpoints" / "step_00000001"))
        a, b = _train_records(whole), _train_records(resumed)
        last = f"step_{steps:08d}"
        scales = [_scaler_scale(whole / "checkpoints" / last), _scaler_scale(resumed / "checkpoints" / last)]
    if sorted(a) != list(range(1, steps + 1)) or sorted(b) != list(range(2, steps + 1)):
        raise RuntimeError(f"logged steps: uninterrupted {sorted(a)}, resumed {sorted(b)}")
    rel = {s: abs(b[s]["loss"] - a[s]["loss"]) / abs(a[s]["loss"]) for s in b}
    judged = [2] if ctx.cuda else sorted(b)
    ok = (all(rel[s] <= TRAIN_LOSS_RTOL for s in judged) and all(a[s]["lr"] == b[s]["lr"] for s in b)
          and scales[0] == scales[1] and all(np.isfinite(r["loss"]) for r in a.values()))
    return {"ok": bool(ok), "precision": "float16 + GradScaler" if ctx.cuda else "bfloat16",
            "losses_uninterrupted": {s: a[s]["loss"] for s in sorted(a)},
            "losses_resumed": {s: b[s]["loss"] for s in sorted(b)}, "relative_loss_diff": rel,
            "judged_steps": judged, "lr_equal": all(a[s]["lr"] == b[s]["lr"] for s in b),
            "grad_scaler_scale": scales}


def timing_train(ctx: Context, head: str) -> dict:
    """The plan's training steps, timed by the trainer itself (``step_s`` in metrics.jsonl)."""
    from mocha_mvs.engine.trainer import train

    plan = timing_plan(ctx.tiny)[f"timing_train_{head}"]
    out = ctx.figures
    out.update(config=plan["config"], steps=plan["steps"], crop=size_key(*plan["crop"]), overrides=plan["overrides"])
    root = ctx.scans(plan["scans"])
    with tempfile.TemporaryDirectory(prefix=f"timing_train_{head}_", dir=ctx.work) as tmp, restored_torch_state():
        run = Path(tmp) / "run"
        with cudnn_benchmark(ctx.device) as benchmark:
            out["cudnn_benchmark"] = benchmark
            _release(ctx)
            memory = _memory_start(ctx)
            t0 = time.perf_counter()
            train(str(ROOT / plan["config"]), [*plan["overrides"], f"data.root={root}", f"device={ctx.device}",
                                               f"out_dir={run}"])
            out["train_wall_s"] = round(time.perf_counter() - t0, 3)  # start-up and the final checkpoint included
            out.update(memory, **_memory_peaks(ctx))
        records = _train_records(run)
    steps = sorted(records)
    if steps != list(range(1, plan["steps"] + 1)):
        raise RuntimeError(f"metrics.jsonl logged steps {steps}, expected 1..{plan['steps']}")
    missing = [k for k in ("step_s", "data_s", "skipped", "skipped_steps") if k not in records[1]]
    if missing:
        raise RuntimeError(f"metrics.jsonl's training records have no {', '.join(missing)} (the trainer's "
                           "per-step timing fields)")
    step_s = [records[s]["step_s"] for s in steps]
    out.update(step_s=step_s, median_step_s=statistics.median(step_s),
               # The first step also pays cuDNN's algorithm search and the allocator's growth.
               median_step_s_after_first=statistics.median(step_s[1:]) if len(step_s) > 1 else None,
               data_s=[records[s]["data_s"] for s in steps],
               median_data_s=statistics.median(records[s]["data_s"] for s in steps),
               skipped=[records[s]["skipped"] for s in steps], skipped_steps=records[steps[-1]]["skipped_steps"],
               losses={s: records[s]["loss"] for s in steps})
    applied = [s for s in steps if not records[s]["skipped"]]
    ok = (bool(applied) and all(np.isfinite(records[s]["loss"]) for s in applied)
          and all(t > 0 for t in step_s))
    return {"ok": bool(ok), **out}


# ------------------------------------------------------------------------------------------- running


SECTION_FUNCTIONS: dict[str, Callable[[Context], dict]] = {
    "stereo_fixture": stereo_fixture, "igev_mvs_fixture": igev_mvs_fixture, "precision_probe": precision_probe,
    "fusion": fusion, "train_resume_mvs": lambda c: train_resume(c, "mvs"),
    "train_resume_stereo": lambda c: train_resume(c, "stereo"), "timing_stereo": timing_stereo,
    "timing_mvs": timing_mvs, "timing_fusion": timing_fusion, "timing_train_mvs": lambda c: timing_train(c, "mvs"),
    "timing_train_stereo": lambda c: timing_train(c, "stereo")}


class Report:
    """``device_check.json``, rewritten atomically after every section: partial (``complete`` false,
    ``ok`` null, what is still to run, the running section's figures so far) until :meth:`finish`."""

    def __init__(self, path: Path | None, head: dict, names: list[str]):
        self.path, self.head, self.names = path, head, list(names)
        self.sections: dict[str, dict] = {}
        self.running: tuple[str, dict] | None = None
        self.start_wall, self.start_cpu = time.perf_counter(), time.process_time()

    def write(self, final: dict | None = None) -> None:
        if self.path is None:
            return
        from mocha_mvs.io.atomic import atomic_open

        pending = [n for n in self.names if n not in self.sections]
        body = {"format": FORMAT, "complete": final is not None, "ok": None, **self.head,
                "seconds": round(time.perf_counter() - self.start_wall, 3),
                "cpu_seconds": round(time.process_time() - self.start_cpu, 3), "sections_pending": pending,
                "running": None if self.running is None else {"name": self.running[0],
                                                              "figures_so_far": self.running[1]},
                **(final or {}), "sections": self.sections}
        with atomic_open(self.path, "w") as f:
            json.dump(clean(body), f, indent=1, allow_nan=False)

    def finish(self, extra: dict) -> dict:
        """The last write: ``ok`` and the totals; returns what was written."""
        self.running = None
        ok = all(s["ok"] is not False for s in self.sections.values())
        self.write({"ok": ok, **extra})
        return {"ok": ok, "seconds": round(time.perf_counter() - self.start_wall, 3)}


def run_sections(ctx: Context, names: list[str], limits: dict[str, float], report: Report | None = None,
                 table: dict[str, Callable[[Context], dict]] | None = None) -> dict:
    """Run ``names`` one after the other, each under its deadline; the report is rewritten after each
    (and whenever a section calls ``ctx.save()``). ``table``: the section functions (tests pass their own)."""
    table = SECTION_FUNCTIONS if table is None else table
    report = report or Report(None, {}, names)
    enforced = can_enforce_deadlines()
    for name in names:
        ctx.figures = {}
        report.running = (name, ctx.figures)
        ctx.save = report.write
        limit = limits.get(name)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            with deadline(limit):
                res = table[name](ctx)
        except DeadlineExceeded as e:
            # Where it was stopped (the innermost frames): which loop or call overran.
            res = {"ok": False, "error": str(e), "stopped_in": traceback.format_exc(limit=-5)}
        except Exception as e:  # noqa: BLE001 - one failing section must not hide the others' results
            res = {"ok": False, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=8)}
        if res["ok"] is False and ctx.figures:
            res["figures_so_far"] = clean(ctx.figures)
        # CPU seconds (all threads) beside the wall time: what a loaded machine distorts least.
        res["seconds"], res["cpu_seconds"] = round(time.perf_counter() - t0, 3), round(time.process_time() - c0, 3)
        res["deadline_s"], res["deadline_enforced"] = limit, enforced and limit is not None
        ctx.save = lambda: None
        _release(ctx)
        report.sections[name] = res
        report.running = None
        report.write()
        status = {True: "ok", False: "FAILED", None: "n/a"}[res["ok"]]
        print(f"{name:20s} {status:6s} {res['seconds']:8.1f} s wall {res['cpu_seconds']:8.1f} s CPU"
              + (f"  {res['error']}" if "error" in res else ""), flush=True)
    return report.sections


def make_synth(root: Path, spec: dict | None = None) -> None:
    """The training sections' scans (:data:`SYNTH`, or ``spec``); needs open3d and trimesh (``mocha synth``)."""
    from mocha_mvs.data.synthetic.generate import generate_scan

    spec = spec or SYNTH
    for k in range(spec["num_scans"]):
        generate_scan(root, k + 1, size=spec["size"], num_views=spec["num_views"], seed=spec["seed"],
                      stereo=True, write_rig=k == 0, lights=spec["lights"], train_only=True)


def carried(rel: PurePath) -> bool:
    """Whether the training timings read ``rel`` (relative to a synth root): the MVS training layout's
    ``Cameras/*.txt``, ``Rectified/`` and ``Depths_raw/``, and the stereo pairs' :data:`STEREO_FILES`."""
    top = rel.parts[0] if rel.parts else ""
    if top == "Cameras":
        return len(rel.parts) == 2
    if top in ("Rectified", "Depths_raw"):
        return len(rel.parts) == 3
    return top == "stereo" and len(rel.parts) == 4 and rel.name in STEREO_FILES


def pack_scans(root: Path, archive: Path) -> int:
    """Write the files of ``root`` that the training timings read into ``archive`` (tar.xz at preset 9:
    its 64 MiB window also finds each stereo left image in the identical Rectified/ one)."""
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and carried(p.relative_to(root))]
    if not files:
        raise MochaInputError(f"{root}: no training scan files to pack")
    tmp = archive.with_name(archive.name + ".tmp")
    with tarfile.open(tmp, "w:xz", preset=9) as tar:
        for p in files:
            tar.add(p, arcname=str(p.relative_to(root)))
    tmp.replace(archive)
    return len(files)


def unpack_scans(archive: Path, folder: Path) -> None:
    with tarfile.open(archive, "r:xz") as tar:
        tar.extractall(folder, filter="data")


def prepare_carry(folder: Path, shared: Path) -> None:
    """Copy what the check reads from ``shared`` into ``folder/shared``, write ``folder/synth_tiny`` and
    pack the training timings' scan into ``folder/synth_train.tar.xz``."""
    from mocha_mvs.testing.precision import Rig

    for rel in SHARED_FILES:
        dst = folder / "shared" / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shared / rel, dst)
    for rel in SHARED_DIRS:
        shutil.copytree(shared / rel, folder / "shared" / rel, dirs_exist_ok=True)
    images = folder / "shared" / DTU / "quarter" / "images"
    images.mkdir(parents=True, exist_ok=True)
    for v in Rig(shared / DTU).views:
        shutil.copyfile(shared / DTU / "quarter" / "images" / f"{v:08d}.png", images / f"{v:08d}.png")
    if (folder / "synth_tiny").exists():
        shutil.rmtree(folder / "synth_tiny")
    make_synth(folder / "synth_tiny")
    with tempfile.TemporaryDirectory(prefix="synth_train_", dir=folder) as tmp:
        make_synth(Path(tmp), TRAIN_SYNTH)
        pack_scans(Path(tmp), folder / TRAIN_ARCHIVE)


def _deadline_arg(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not sep or name not in SECTIONS or not seconds > 0:
        raise MochaInputError(f"--deadline {text}: expected SECTION=SECONDS with SECTION one of "
                              f"{', '.join(SECTIONS)} and SECONDS > 0")
    return name, seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="cuda (default), cuda:N or cpu")
    p.add_argument("--tiny", action="store_true", help="every size shrunk, for CI on the CPU")
    p.add_argument("--out", type=Path, help="folder of the JSON report (device_check.json)")
    p.add_argument("--shared", type=Path, default=None,
                   help="the shared/ folder (fixtures, DTU scan 24, cones); default .device_carry/check/shared "
                        "when it exists, else ../shared")
    p.add_argument("--synth", type=Path, default=None,
                   help="tiny mocha-synth scans for the training sections; default .device_carry/check/synth_tiny "
                        "when it exists, else rendered when first needed (needs open3d)")
    p.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections, in this order")
    p.add_argument("--deadline-scale", type=float, default=1.0, metavar="F",
                   help="multiply every section's deadline by F (default 1)")
    p.add_argument("--deadline", nargs="+", default=[], metavar="SECTION=SECONDS",
                   help="set these sections' deadlines (after --deadline-scale)")
    p.add_argument("--prepare-carry", type=Path, metavar="DIR",
                   help="copy what the check reads into DIR and write its scans there, then exit")
    a = p.parse_args(argv)
    try:
        return _main(a)
    except MochaError as e:
        print(f"device_check: {e}", file=sys.stderr)
        return 2


def _main(a: argparse.Namespace) -> int:
    shared = a.shared or (CARRY / "shared" if (CARRY / "shared").is_dir() else ROOT.parent / "shared")
    if a.prepare_carry is not None:
        prepare_carry(a.prepare_carry, ROOT.parent / "shared" if a.shared is None else a.shared)
        print(f"wrote {a.prepare_carry}")
        return 0
    if a.out is None:
        raise MochaInputError("--out DIR is required (the folder of the JSON report)")
    if not a.deadline_scale > 0:
        raise MochaInputError(f"--deadline-scale {a.deadline_scale}: must be > 0")
    limits = deadlines(a.tiny, a.deadline_scale, dict(map(_deadline_arg, a.deadline)))
    if not (shared / "reference" / "random_weights.py").is_file():
        raise MochaInputError(f"--shared {shared}: no reference/random_weights.py there (run "
                              "tools/prepare_device_carry.sh, or pass the shared/ folder)")
    if a.synth is not None and not (a.synth / "Cameras" / "pair.txt").is_file():
        raise MochaInputError(f"--synth {a.synth}: no Cameras/pair.txt there (not a mocha synth root)")
    device = resolve_device(a.device)
    names = list(dict.fromkeys(a.only or SECTIONS))
    head = {"tiny": a.tiny, "device": str(device), "deadlines_s": {n: limits[n] for n in names},
            "machine": machine(device)}
    report = Report(a.out / REPORT, head, names)
    report.write()  # the machine at once: a run that dies in its first section still says where it ran
    with tempfile.TemporaryDirectory(prefix="device_check_") as tmp:
        ctx = Context(device=device, tiny=a.tiny, shared=shared.resolve(), work=Path(tmp),
                      synth=a.synth.resolve() if a.synth is not None else None)
        print(f"device check on {device} ({'tiny' if a.tiny else 'full'} sizes), shared {ctx.shared}", flush=True)
        run_sections(ctx, names, limits, report)
    head["machine"]["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    done = report.finish({})
    print(f"{'all sections passed' if done['ok'] else 'SOME SECTIONS FAILED'} in {done['seconds']:.1f} s; "
          f"report {a.out / REPORT}")
    return 0 if done["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
