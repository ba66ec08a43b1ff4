"""Float32 islands under mixed precision: code that must not run in float16 or bfloat16.

``torch.autocast`` runs matmuls and convolutions in float16 (CUDA) or bfloat16 (CPU). That is right
for the networks' convolutions and wrong for three kinds of arithmetic, which therefore run here with
autocast switched off and float16/bfloat16 inputs promoted to float32 (as the upstream codes keep
them in float32):

* camera maths. The DTU rig translates by hundreds of millimetres, so ``K @ [R | t]`` has entries of
  ~1e5 already at 1/4 of 640x512 (fx ~ 723, t ~ 190 mm): beyond float16's largest value (65504), so
  the projection matrix is ``inf`` and its inverse NaN; bfloat16 keeps 8 significant bits, so the
  same entries are off by hundreds;
* sampling coordinates (plane-sweep, depth and disparity warps, 1-D lookups). A pixel coordinate
  near 1600 has a float16 spacing of 1 px and a bfloat16 spacing of 8 px;
* the correlation volumes the update operator looks up, whose values it reads directly.

:func:`float32_math` is the decorator for such functions, :func:`autocast_off` the context for a
block inside a network's forward, :func:`promote_half` the cast. Float32 and float64 inputs pass
unchanged, so a float32 run does bit for bit what it did without them.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["HALF_DTYPES", "promote_half", "autocast_off", "float32_math"]

HALF_DTYPES = (torch.float16, torch.bfloat16)


def promote_half(x):
    """``x.float()`` for a float16/bfloat16 tensor; any other value (float32/64 tensor, int tensor,
    number, array) is returned as it is.

    Example:
        >>> [promote_half(torch.ones(2, dtype=t)).dtype for t in (torch.bfloat16, torch.float64)]
        [torch.float32, torch.float64]
    """
    return x.float() if isinstance(x, torch.Tensor) and x.dtype in HALF_DTYPES else x


class _NoAutocast:
    """Stands in for ``torch.autocast`` on device types that have no autocast (e.g. ``meta``)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None


def _has_autocast(device_type: str) -> bool:
    available = getattr(torch.amp, "is_autocast_available", None)  # torch >= 2.4
    return available(device_type) if available is not None else device_type in ("cpu", "cuda")


def autocast_off(device: torch.device | str):
    """A context with autocast disabled on ``device``'s type (``torch.autocast(..., enabled=False)``).

    Tensors made inside keep the dtype of their inputs, so promote half inputs
    (:func:`promote_half`) before using them there.

    Example:
        >>> with torch.autocast("cpu", dtype=torch.bfloat16), autocast_off("cpu"):
        ...     (torch.ones(2, 2) @ torch.ones(2, 2)).dtype
        torch.float32
    """
    device_type = torch.device(device).type
    if not _has_autocast(device_type):
        return _NoAutocast()
    return torch.autocast(device_type=device_type, enabled=False)


def _device_types(values) -> list[str]:
    types = []
    for v in values:
        if isinstance(v, torch.Tensor) and v.device.type not in types:
            types.append(v.device.type)
    return types


def float32_math(fn):
    """Decorator: run ``fn`` with autocast off on the devices of its tensor arguments and its
    float16/bfloat16 tensor arguments promoted to float32 (positional and keyword arguments; tensors
    inside lists are not looked at). Its results are then float32 (float64 for float64 inputs).

    Example:
        >>> @float32_math
        ... def mm(a, b):
        ...     return a @ b
        >>> with torch.autocast("cpu", dtype=torch.bfloat16):
        ...     mm(torch.ones(2, 2), torch.ones(2, 2, dtype=torch.bfloat16)).dtype
        torch.float32
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        args = tuple(promote_half(a) for a in args)
        kwargs = {k: promote_half(v) for k, v in kwargs.items()}
        return _call_without_autocast(fn, _device_types((*args, *kwargs.values())), args, kwargs)

    return wrapper


def _call_without_autocast(fn, device_types: list[str], args, kwargs):
    if not device_types:
        return fn(*args, **kwargs)
    with autocast_off(device_types[0]):
        return _call_without_autocast(fn, device_types[1:], args, kwargs)
