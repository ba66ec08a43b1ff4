"""The GPU machine's missing packages, for the tests of what runs there (tools/prepare_device_carry.sh
lists what it has): plyfile, open3d, trimesh and pycolmap are installed here, so a test puts a folder
of stand-ins first on ``PYTHONPATH`` whose import raises ``ImportError``, as on that machine. A
subprocess's environment, not ``sys.modules`` of the test process: the test process has imported
them already, and a child must start from nothing."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MISSING = ("plyfile", "open3d", "trimesh", "pycolmap")
MESSAGE = "not installed on the GPU machine"


def environment(folder: Path) -> dict[str, str]:
    """``os.environ`` with ``PYTHONPATH`` led by ``folder``, which gets one stand-in per :data:`MISSING`."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in MISSING:
        (folder / f"{name}.py").write_text(f"raise ImportError('{name} is {MESSAGE}')\n")
    path = [str(folder), str(REPO)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
