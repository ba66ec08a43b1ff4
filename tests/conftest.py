"""Fixtures shared by several test files."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def no_tf32():
    """Full float32 matmuls and convolutions for the fixture comparisons, whatever the device.

    On Ampere and later GPUs torch may run float32 matmuls (``allow_tf32``, off by default) and cuDNN
    convolutions (on by default) in TF32, with 10 mantissa bits: errors of ~1e-3 relative, far above the
    fixtures' tolerances. CPU kernels ignore both switches. Module-scoped, so it is in force before
    the module-scoped fixtures that run the networks; the previous values come back afterwards.
    """
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved
