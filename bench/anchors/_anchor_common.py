"""What the anchor runners share: offline timm, the fixtures' weight recipe, process measurements.

The runners are started as subprocesses with PYTHONPATH set to the official checkout; this module sits
beside them and is imported from the runner's own folder. It imports nothing of the official code.
"""

from __future__ import annotations

import importlib.util
import os
import resource
import sys
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2].parent / "shared"


def force_timm_offline() -> None:
    """Make every ``timm.create_model`` call build without pretrained weights.

    The official feature nets ask for ImageNet weights (``pretrained=True``), which would download; every
    weight is overwritten by the strict load of the recipe afterwards, so building them untrained
    changes nothing but the download. Patched in this process only; the checkout stays untouched.
    """
    import timm

    original = timm.create_model
    if getattr(original, "_offline", False):
        return

    def create_model(*args, **kwargs):
        kwargs["pretrained"] = False
        return original(*args, **kwargs)

    create_model._offline = True
    timm.create_model = create_model


def recipe_state(keys_tsv: Path) -> dict:
    """The fixtures' deterministic weights (seed 0, gain 1) under the official names of ``keys_tsv``."""
    spec = importlib.util.spec_from_file_location("random_weights", SHARED / "reference" / "random_weights.py")
    rw = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rw)
    return rw.make_state_dict(rw.read_keys(str(keys_tsv)), seed=0, gain=1.0)


def cpu_jiffies() -> tuple[int, int]:
    """(busy jiffies of all CPUs, jiffies per second) from /proc/stat."""
    with open("/proc/stat") as f:
        parts = [int(v) for v in f.readline().split()[1:]]
    return sum(parts) - parts[3] - parts[4], os.sysconf("SC_CLK_TCK")


def versions() -> dict:
    import torch

    out = {"python": sys.executable, "torch": torch.__version__}
    try:
        import timm

        out["timm"] = timm.__version__
    except ImportError:
        pass
    return out


def peak_rss_gb() -> float:
    """This process's own peak resident set (weights, activations, runtime) in GB (ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2
