"""Issue 18, devices: ``--device`` and ``--precision`` on ``mocha mvs``, ``mocha stereo``, ``mocha demo``
and ``mocha fuse`` (:mod:`mocha_mvs.device`).

The machine the tests run on has no GPU, so: the networks run under CPU autocast (bf16) on tiny real
inputs with the bundled models and are held to float32's result; a GPU asked for is a one-line error;
what is chosen only on CUDA (``cudnn.benchmark``, ``auto`` picking the GPU) is checked with CUDA
faked (``torch.cuda.is_available`` patched). The fusion's CUDA settings run on the CPU in
``test_fusion.py``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mocha_mvs.cli import build_parser, main
from mocha_mvs.device import PRECISIONS, autocast_dtype, cudnn_benchmark, resolve_device
from mocha_mvs.errors import MochaInputError
from mocha_mvs.inference import mvs_output_paths
from mocha_mvs.io.images import read_image, write_image
from mocha_mvs.io.pfm import read_pfm

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CONES = DATA / "middlebury_v2_4pairs" / "cones"
SCAN24 = DATA / "dtu_scan24"
COMMANDS = ("mvs", "stereo", "demo", "fuse")


def _fake_gpus(monkeypatch, count: int) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)


# ---- resolution and settings ----------------------------------------------------------------------

def test_auto_is_the_gpu_where_torch_sees_one(monkeypatch):
    _fake_gpus(monkeypatch, 0)
    assert resolve_device("auto") == torch.device("cpu")
    _fake_gpus(monkeypatch, 2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device("cuda", local_rank=1) == torch.device("cuda", 1)
    with pytest.raises(MochaInputError, match="GPU 2 asked for, torch sees 2"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("name, message", [("cuda", "torch sees no CUDA GPU"), ("cuda:0", "torch sees no CUDA GPU"),
                                           ("mps", "expected auto, cpu, cuda or cuda:N")])
def test_unusable_devices_are_input_errors(monkeypatch, name, message):
    _fake_gpus(monkeypatch, 0)
    with pytest.raises(MochaInputError, match=message):
        resolve_device(name)
    with pytest.raises(MochaInputError, match="expected one of fp32, bf16, fp16"):
        autocast_dtype("fp64")


def test_cudnn_benchmark_is_set_only_on_cuda_and_restored(monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)  # restored after the test
    with cudnn_benchmark("cpu") as applied:
        assert not applied and not torch.backends.cudnn.benchmark
    # torch.device("cuda") needs no GPU: the choice is by device type.
    with cudnn_benchmark(torch.device("cuda", 0)) as applied:
        assert applied and torch.backends.cudnn.benchmark
    assert not torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = True
    with cudnn_benchmark("cuda", enabled=False) as applied:
        assert applied and not torch.backends.cudnn.benchmark
    assert torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = False
    monkeypatch.setattr(torch, "are_deterministic_algorithms_enabled", lambda: True)
    with cudnn_benchmark("cuda") as applied:  # timed algorithm choices would differ between runs
        assert not applied and not torch.backends.cudnn.benchmark


# ---- the options on the commands ------------------------------------------------------------------

def _subparser(command: str):
    return next(a for a in build_parser()._actions if a.dest == "command").choices[command]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_offers_device_auto_and_precision_fp32(command):
    actions = {a.dest: a for a in _subparser(command)._actions}
    assert actions["device"].default == "auto"
    assert actions["precision"].default == "fp32" and tuple(actions["precision"].choices) == PRECISIONS
    if command == "fuse":  # fusion is geometry: the help says the option selects nothing there
        assert "selects nothing" in actions["precision"].help and "float32" in actions["precision"].help


@pytest.mark.parametrize("command", COMMANDS)
def test_precision_fp64_is_refused_by_argparse(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        _subparser(command).parse_args(["--precision", "fp64"])
    assert exit_.value.code == 2
    assert "invalid choice: 'fp64'" in capsys.readouterr().err


def test_help_still_loads_no_torch():
    code = "import sys; from mocha_mvs.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


# ---- tiny inputs ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> tuple[Path, Path]:
    """Middlebury cones (rows 37:337) at 96x64, as PNG files."""
    d = tmp_path_factory.mktemp("cones")
    for name in ("im2.png", "im6.png"):
        image = read_image(CONES / name)[37:337]
        write_image(d / name, cv2.resize(image, (96, 64), interpolation=cv2.INTER_AREA))
    return d / "im2.png", d / "im6.png"


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Path:
    """The real DTU scan 24 sample (quarter resolution); mocha mvs resizes it to 128x96."""
    d = tmp_path_factory.mktemp("scan24") / "scan24"
    d.mkdir()
    (d / "images").symlink_to(SCAN24 / "quarter" / "images", target_is_directory=True)
    (d / "cams").symlink_to(SCAN24 / "quarter" / "cams", target_is_directory=True)
    shutil.copy(SCAN24 / "pair.txt", d / "pair.txt")
    return d


def _errors(got: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    err = np.abs(got.astype(np.float64) - ref)
    return {"max": float(err.max()), "median": float(np.median(err))}


# ---- bf16 on the CPU, held to fp32 ----------------------------------------------------------------
# bfloat16 keeps 8 significant bits: the convolutions move the estimate a little, the geometry stays
# float32 (test_precision.py). Each bound is the value measured on these files with the bundled model
# (run with -s to print it) plus a margin of ~1.5x for other CPUs' bf16 kernels, as in test_precision.py:
# stereo-tiny-synth on the 96x64 cones, 0.060 / 0.010 px (max / median); mvs-tiny-synth on DTU view 0 at
# 128x96 with 3 views, 4.17 / 0.169 mm, against 9 to 18 mm between neighbouring planes of its 48-plane
# sweep at this view's depths (573..814 mm; the max is at a few pixels where the estimate is ambiguous,
# the median is the tight check).
STEREO_BF16_PX = {"max": 0.1, "median": 0.015}
MVS_BF16_MM = {"max": 6.0, "median": 0.25}


def test_stereo_bf16_on_the_cpu_is_close_to_fp32(pair, tmp_path, capsys):
    left, right = pair
    disp = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / f"{precision}.pfm"
        assert main(["stereo", "--weights", "stereo-tiny-synth", str(left), str(right), "--out", str(out),
                     "--device", "cpu", "--precision", precision]) == 0
        assert f"on cpu ({precision})" in capsys.readouterr().out
        disp[precision] = read_pfm(out)
    assert disp["bf16"].shape == (64, 96) and disp["bf16"].dtype == np.float32
    assert np.isfinite(disp["bf16"]).all()
    assert disp["fp32"].max() > 5  # a real disparity map, not a flat one that any precision reproduces
    stats = _errors(disp["bf16"], disp["fp32"])
    print(f"\nmocha stereo bf16 vs fp32: {stats} px")
    assert all(stats[k] <= STEREO_BF16_PX[k] for k in STEREO_BF16_PX), stats


def test_mvs_bf16_on_the_cpu_is_close_to_fp32(scan, tmp_path, capsys):
    maps = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / precision
        assert main(["mvs", "--weights", "mvs-tiny-synth", "--scan-dir", str(scan), "--out", str(out),
                     "--ref-views", "0", "--views", "3", "--image-size", "128x96", "--no-progress",
                     "--device", "cpu", "--precision", precision]) == 0
        assert f"cpu {precision})" in capsys.readouterr().out
        paths = mvs_output_paths(str(out), 0)
        maps[precision] = read_pfm(paths["depth"]), read_pfm(paths["confidence"])
    depth, conf = maps["bf16"]
    assert depth.shape == conf.shape == (96, 128)
    assert np.isfinite(depth).all() and (depth > 0).all()
    assert np.isfinite(conf).all() and ((conf >= 0) & (conf <= 1)).all()
    stats = _errors(depth, maps["fp32"][0])
    print(f"\nmocha mvs bf16 vs fp32: {stats} mm")
    assert all(stats[k] <= MVS_BF16_MM[k] for k in MVS_BF16_MM), stats


# ---- a GPU that is not there ----------------------------------------------------------------------

def test_mocha_mvs_device_cuda_without_a_gpu_exits_2_in_one_line(scan, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")  # no GPU, also where the tests run on a machine with one
    proc = subprocess.run([sys.executable, "-m", "mocha_mvs", "mvs", "--weights", "mvs-tiny-synth", "--scan-dir",
                           str(scan), "--out", str(out), "--device", "cuda"],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("mocha mvs: error: --device cuda: torch sees no CUDA GPU") and "--device cpu" in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["stereo", "demo", "fuse"])
def test_device_cuda_without_a_gpu_fails_before_writing(command, pair, scan, tmp_path, monkeypatch, capsys):
    _fake_gpus(monkeypatch, 0)
    out = tmp_path / "out"
    argv = {"stereo": ["stereo", "--weights", "stereo-tiny-synth", str(pair[0]), str(pair[1]), "--out", str(out)],
            "demo": ["demo", "--out", str(out)],
            "fuse": ["fuse", "--scan-dir", str(scan), "--depth-dir", str(tmp_path), "--out", str(out)]}[command]
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"mocha {command}: error: --device cuda: torch sees no CUDA GPU" in err
    assert not out.exists()
