"""The `mocha` entry point: subcommands listed, user errors as one line with exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mocha_mvs.cli import COMMANDS, main

DTU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dtu_scan24"


def _mocha(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocha_mvs", *args], capture_output=True, text=True, timeout=120)


def test_help_lists_every_subcommand():
    out = _mocha("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert name in out.stdout


def test_check_real_scan(capsys):
    assert main(["check", str(DTU / "quarter"), "--pair", str(DTU / "pair.txt")]) == 0
    out = capsys.readouterr().out
    assert "49 with image and camera" in out and "400x300" in out and "min_interval" in out


@pytest.mark.parametrize("extra, expected", [
    (["--depth-line", "min_max"], "expected a depth line of variant min_max"),
    (["--cam-dir", "nope"], "camera folder nope/ not found"),
])
def test_user_error_is_one_line_exit_2(extra, expected):
    out = _mocha("check", str(DTU / "quarter"), "--pair", str(DTU / "pair.txt"), *extra)
    assert out.returncode == 2
    assert expected in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_missing_scan_is_exit_2(tmp_path):
    out = _mocha("check", str(tmp_path / "missing"))
    assert out.returncode == 2 and "scan folder not found" in out.stderr and "Traceback" not in out.stderr
