"""Runtime shape guards for the public tensor functions.

``check_shape(t, ("B", 3, "H", "W"), "depth")`` checks the rank and every integer dimension, and
that a symbolic name is bound to one size across the tensors checked with the same ``dims`` dict.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["ShapeError", "check_shape"]


class ShapeError(ValueError):
    """A tensor of the wrong shape reached a function that documents its shapes."""


def check_shape(t: torch.Tensor, expected: Sequence[int | str], name: str,
                dims: dict[str, int] | None = None) -> None:
    """Raise :class:`ShapeError` unless ``t`` has the ``expected`` shape.

    Args:
        t: the tensor.
        expected: one entry per dimension: an int (exact size), a str (a symbolic size, bound on
            first use in ``dims``) or ``"*"`` (any size).
        name: the argument name used in the message.
        dims: shared bindings of the symbolic sizes; pass one dict to several calls to tie them.
    """
    if not isinstance(t, torch.Tensor):
        raise ShapeError(f"{name}: expected a tensor of shape {tuple(expected)}, got {type(t).__name__}")
    if t.dim() != len(expected):
        raise ShapeError(f"{name}: expected shape {tuple(expected)}, got {tuple(t.shape)}")
    bound = {} if dims is None else dims
    for axis, (want, got) in enumerate(zip(expected, t.shape, strict=True)):
        if want == "*":
            continue
        if isinstance(want, int):
            if got != want:
                raise ShapeError(f"{name}: expected shape {tuple(expected)}, got {tuple(t.shape)} (axis {axis})")
        elif want in bound and bound[want] != got:
            raise ShapeError(f"{name}: expected {want}={bound[want]} on axis {axis}, got shape {tuple(t.shape)}")
        else:
            bound[want] = got
