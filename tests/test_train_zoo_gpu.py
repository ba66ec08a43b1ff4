"""Issue 18: ``tools/train_zoo_gpu.sh --cpu-smoke``, the CPU twin of the GPU recipe of the bundled models:
the carried scans are rendered and packed here (``tools/prepare_device_carry.sh zoo-smoke``), then, as on
the GPU machine, with plyfile, open3d, trimesh and pycolmap unimportable (issue 25), unpacked, both heads
train for two steps with the GPU run's overrides, and the weights, metrics, curves and summaries are
written."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path, PurePath

import cv2
import numpy as np
import pytest
from gpu_machine import MESSAGE, MISSING, environment

from mocha_mvs.api import load_model

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "tools" / "train_zoo_gpu.sh"


@pytest.fixture(scope="module")
def carry(tmp_path_factory) -> Path:
    """The toy scans' carry folder, rendered here: ``mocha synth`` needs open3d."""
    folder = tmp_path_factory.mktemp("zoo_gpu_carry")
    proc = subprocess.run(["bash", str(REPO / "tools" / "prepare_device_carry.sh"), "zoo-smoke"], cwd=REPO,
                          env={**os.environ, "DEVICE_CARRY": str(folder)}, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return folder


@pytest.fixture(scope="module")
def gpu_machine(carry, tmp_path_factory) -> dict[str, str]:
    """The smoke run's environment: the carry folder, and the GPU machine's missing packages blocked."""
    return {**environment(tmp_path_factory.mktemp("gpu_machine")), "DEVICE_CARRY": str(carry)}


@pytest.fixture(scope="module")
def smoke(gpu_machine, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("zoo_gpu") / "out"
    proc = subprocess.run(["bash", str(SCRIPT), "--cpu-smoke", str(out)], cwd=REPO, env=gpu_machine,
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return out


def test_the_smoke_run_cannot_import_what_the_gpu_machine_lacks(smoke, gpu_machine):
    assert not (smoke / "carry").exists()  # it trained on the carried scans, rendering nothing
    for name in MISSING:
        proc = subprocess.run([sys.executable, "-c", f"import {name}"], cwd=REPO, env=gpu_machine,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 1 and MESSAGE in proc.stderr, name


def _pack_scans():
    spec = importlib.util.spec_from_file_location("pack_scans", REPO / "tools" / "pack_scans.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("head, name, key, value", [("mvs", "mvs-tiny-synth", "num_depths", 48),
                                                    ("stereo", "stereo-tiny-synth", "max_disp", 192)])
def test_both_heads_train_and_export(smoke, head, name, key, value):
    model = load_model(smoke / f"{name}-gpu.safetensors", expect_head=f"mocha_{head}")
    assert getattr(model.config, key) == value and model.config.iters == 8  # the zoo recipe's architecture
    records = [json.loads(line) for line in (smoke / f"metrics_{head}.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2] and all(np.isfinite(r["loss"]) for r in steps)
    assert [r["step"] for r in records if "val" in r] == [2]
    curves = cv2.imread(str(smoke / f"curves_{head}.png"))
    assert curves.shape == (440, 640, 3) and curves.min() < 128  # two panels with something drawn
    assert (smoke / f"summary_{head}.md").read_text().startswith("| steps | mean loss |")


def test_the_archive_holds_only_what_the_configs_read(carry):
    pack = _pack_scans()
    with tarfile.open(carry / "zoo-smoke" / "scans.tar.xz") as tar:
        names = tar.getnames()
    assert names and all(pack.wanted(PurePath(n)) for n in names)
    assert "synth_stereo/stereo/scan1/00000000/im0.png" in names
    assert "synth_mvs/Cameras/pair.txt" in names and "synth_mvs/Depths_raw/scan2/depth_map_0002.pfm" in names
    assert not any(n.endswith("disp1GT.pfm") or "/Depths/" in n for n in names)


def test_an_existing_output_is_not_overwritten(smoke):
    before = (smoke / "mvs-tiny-synth-gpu.safetensors").read_bytes()
    proc = subprocess.run(["bash", str(SCRIPT), "--cpu-smoke", str(smoke)], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "exists" in proc.stderr
    assert (smoke / "mvs-tiny-synth-gpu.safetensors").read_bytes() == before
