"""Issue 30: ``mocha sfm`` / ``mocha reconstruct`` give the same files run to run, and a failed run leaves
no output folder (or, after a finished stage, ``OUT.partial`` that the rerun resumes from).

The pycolmap tests run SfM on 4 DTU quarter images shrunk to 320 px (the smallest size at which all 4
register with one camera: at 256 px 2 do), a few seconds each.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import dtu_hull as dh
import numpy as np
import pytest

from mocha_mvs.cli import main
from mocha_mvs.custom.sfm import staged_output
from mocha_mvs.errors import MochaInputError

pytestmark = pytest.mark.skipif(not dh.DTU.is_dir(), reason="../shared/data/dtu_scan24 is not present")
SMALL = [0, 1, 9, 10]  # view 0 and its three best neighbours
SIZE = "320"


def _tree(root) -> dict[str, bytes]:
    files = {}
    for folder, _, names in os.walk(root):
        for n in names:
            p = os.path.join(folder, n)
            with open(p, "rb") as f:
                files[os.path.relpath(p, root)] = f.read()
    return files


def _one_line_error(capfd) -> str:
    # capfd, not capsys: COLMAP's own log goes to file descriptor 2 and would be a second line.
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


# ------------------------------------------------------------------------------------------ staging, no pycolmap
def test_staged_output_appears_only_on_success(tmp_path):
    out = tmp_path / "out"
    with staged_output(out, lambda w: [], say=lambda m: None) as work:
        assert work == str(out) + ".partial" and not out.exists()
        (tmp_path / "out.partial" / "a.txt").write_text("a")
    assert (out / "a.txt").read_text() == "a" and not (tmp_path / "out.partial").exists()
    # A folder that already holds files (a finished run) is worked on in place.
    with staged_output(out, lambda w: [], say=lambda m: None) as work:
        assert work == str(out)


def test_staged_output_failing_before_any_stage_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(MochaInputError, match="^bad photos$"), staged_output(out, lambda w: [], say=lambda m: None):
        raise MochaInputError("bad photos")
    assert os.listdir(tmp_path) == []


def test_staged_output_keeps_finished_stages_and_says_so(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(MochaInputError) as e, staged_output(out, lambda w: ["features"], say=lambda m: None):
        raise MochaInputError("mapping failed")
    msg = str(e.value)
    assert msg.startswith("mapping failed [") and "features" in msg and "out.partial" in msg and "resumes" in msg
    assert not out.exists() and (tmp_path / "out.partial").is_dir()
    lines: list[str] = []
    with staged_output(out, lambda w: ["features"], say=lines.append) as work:
        assert work == str(out) + ".partial"
    assert out.is_dir() and not (tmp_path / "out.partial").exists() and "resuming in" in lines[0]


def test_a_single_photo_is_refused_and_leaves_no_folder(tmp_path, capfd):
    out = tmp_path / "out"
    assert main(["sfm", dh.photos(tmp_path, [0]), str(out)]) == 2
    assert "found 1 images" in _one_line_error(capfd)
    assert sorted(os.listdir(tmp_path)) == ["photos"]


# ------------------------------------------------------------------------------------------ with pycolmap
@pytest.fixture(scope="module")
def small_photos(tmp_path_factory):
    pytest.importorskip("pycolmap")
    return dh.photos(tmp_path_factory.mktemp("repro"), SMALL)


def _reconstruct(photos: str, out) -> list[str]:
    return ["reconstruct", photos, str(out), "--max-size", SIZE, "--single-camera", "--views", "3", "--no-progress",
            "--threads", "2"]


def test_two_reconstruct_runs_give_identical_files(small_photos, tmp_path, capsys):
    assert main(_reconstruct(small_photos, tmp_path / "a")) == 0
    assert main(_reconstruct(small_photos, tmp_path / "b")) == 0
    capsys.readouterr()
    a, b = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    assert {"sparse/images.bin", "scan/views.txt", "fused.ply"} <= set(a)
    assert set(a) == set(b)
    # Every file, the SQLite database and the depth maps included.
    differ = sorted(k for k in a if a[k] != b[k])
    assert differ == [], differ
    assert sorted(os.listdir(tmp_path)) == ["a", "b"]  # no .partial left


@pytest.mark.parametrize("case", ["corrupt", "no_shared_features"])
def test_photos_without_a_model_give_one_line_and_no_folder(case, tmp_path, capfd):
    pytest.importorskip("pycolmap")
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        if case == "corrupt":
            (photos / f"{i}.jpg").write_bytes(b"\xff\xd8\xff\xe0 not a jpeg" + rng.bytes(64))
        else:
            from PIL import Image

            # Independent noise: plenty of SIFT features, none shared between two photos.
            Image.fromarray(rng.integers(0, 256, (150, 200), dtype=np.uint8)).save(photos / f"{i}.png")
    out = tmp_path / "out"
    assert main(["sfm", str(photos), str(out), "--single-camera"]) == 2
    line = _one_line_error(capfd)
    assert str(photos) in line, line
    assert ("read features from 0 of 4 photos" if case == "corrupt" else "registered no image") in line, line
    assert sorted(os.listdir(tmp_path)) == ["photos"]


def test_sfm_killed_then_rerun_finishes(small_photos, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mocha_mvs", "sfm", small_photos, str(out), "--max-size", SIZE, "--single-camera"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = tmp_path / "out.partial"
    deadline = time.monotonic() + 60
    # Killed once the features are being written: SfM is under way, nothing finished.
    while not (partial / "database.db.tmp").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "SfM ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists() and partial.is_dir()
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert "resuming in" in rerun.stdout and (out / "scan" / "views.txt").is_file()
    assert sorted(os.listdir(tmp_path)) == ["out"]
