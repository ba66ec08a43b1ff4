"""Issue 25: what runs on the GPU machine (the trainer, ``mocha train``, ``load_model``, the training
summary, PLY writing) imports none of plyfile, open3d, trimesh and pycolmap, which that machine lacks;
reading a PLY, which needs plyfile, says so in one line. Each check is a fresh interpreter with the
four made unimportable (``tests/gpu_machine.py``)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from gpu_machine import MESSAGE, MISSING, REPO, environment

from mocha_mvs.io.ply import read_ply


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, str]:
    return environment(tmp_path_factory.mktemp("gpu_machine"))


def _python(env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("name", MISSING)
def test_the_stand_ins_make_the_packages_unimportable(env, name):
    proc = _python(env, "-c", f"import {name}")
    assert proc.returncode == 1 and f"ImportError: {name} is {MESSAGE}" in proc.stderr


def test_the_library_the_trainer_and_load_model_import_without_them(env):
    code = ("import sys, mocha_mvs.io, mocha_mvs.engine.trainer, mocha_mvs.api, mocha_mvs.inference\n"
            "from mocha_mvs.api import load_model\n"
            "heads = [type(load_model(n)).__name__ for n in ('mvs-tiny-synth', 'stereo-tiny-synth')]\n"
            f"print(heads, [m for m in {MISSING!r} if m in sys.modules])\n")
    proc = _python(env, "-c", code)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == "['MochaMVS', 'MochaStereo'] []"


def test_mocha_train_help_runs_without_them(env):
    proc = _python(env, "-m", "mocha_mvs", "train", "--help")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "--config" in proc.stdout and "--resume" in proc.stdout


def test_the_training_summary_and_its_curves_need_none_of_them(env, tmp_path):
    records = [{"step": s, "loss": 1.0 / s, "grad_norm": 2.0, "lr": 1e-3} for s in (1, 2, 3)]
    records.append({"step": 3, "val": {"epe": 1.5, "n_valid": 10}, "val_s": 0.5})
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    proc = _python(env, "tools/summarise_training.py", str(tmp_path), "--png", str(tmp_path / "curves.png"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("| steps | mean loss |") and "| 3 | 1.5 |" in proc.stdout
    assert cv2.imread(str(tmp_path / "curves.png")).shape == (440, 640, 3)  # loss and validation panels


def test_ply_writing_needs_no_plyfile_and_reading_names_it(env, tmp_path):
    code = ("import sys, numpy as np\n"
            "from mocha_mvs.errors import MochaInputError\n"
            "from mocha_mvs.io.ply import POINT_RECORD, PointStream, read_ply, write_ply\n"
            "out = sys.argv[1]\n"
            "xyz = np.arange(12, dtype=np.float32).reshape(4, 3)\n"
            "write_ply(out + '/a.ply', xyz, rgb=np.full((4, 3), 7, np.uint8), confidence=np.ones(4))\n"
            "records = np.zeros(5, POINT_RECORD)\n"
            "records['xyz'] = np.arange(15).reshape(5, 3)\n"
            "with PointStream(out + '/b.ply', POINT_RECORD) as stream:\n"
            "    stream.write(records[:2]).result()\n"
            "    stream.write(records[2:]).result()\n"
            "try:\n"
            "    read_ply(out + '/a.ply')\n"
            "except MochaInputError as e:\n"
            "    print(e)\n")
    proc = _python(env, "-c", code, str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout == f"{tmp_path / 'a.ply'}: reading a PLY file needs plyfile, which is not installed " \
                          "(pip install plyfile)\n"
    # Here, with plyfile, the files written without it read back as written.
    a, b = read_ply(tmp_path / "a.ply"), read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(a.xyz, np.arange(12, dtype=np.float32).reshape(4, 3))
    np.testing.assert_array_equal(a.rgb, np.full((4, 3), 7, np.uint8))
    np.testing.assert_array_equal(a.confidence, np.ones(4, np.float32))
    np.testing.assert_array_equal(b.xyz, np.arange(15, dtype=np.float32).reshape(5, 3))
    assert b.rgb.shape == (5, 3) and not b.rgb.any()
