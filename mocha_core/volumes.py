"""Cost volumes behind one interface: group-wise correlation (GwcNet) of a reference feature map with
a source feature map sampled at D hypotheses.

A ``CostVolume`` turns ``ref: B x C x H x W`` and hypotheses into ``B x G x D x H x W``. Two ways to get
the source samples share the same correlation:

* stereo: the source is shifted horizontally by each integer disparity ``d = 0..D-1`` (zero where
  ``x < d``), done in place without materialising the shifted copies (``GroupCorrelation.stereo``);
* MVS: the source is warped by a plane sweep (``mocha_core.geometry.plane_sweep_warp`` gives
  ``B x C x D x H x W``) and correlated with ``GroupCorrelation.from_warped``.
"""

from __future__ import annotations

from typing import Protocol

import torch

from mocha_core.checks import check_shape

__all__ = ["CostVolume", "groupwise_correlation", "GroupCorrelation", "build_gwc_volume"]


class CostVolume(Protocol):
    """``ref: B x C x H x W`` + hypotheses -> ``B x G x D x H x W``."""

    num_groups: int

    def from_warped(self, ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor: ...


def groupwise_correlation(a: torch.Tensor, b: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Mean over each group of ``C / G`` channels of ``a * b`` (GwcNet Eq. 2).

    Args:
        a, b: ``B x C x ...`` (same shape, C divisible by G).

    Returns:
        ``B x G x ...``.
    """
    if a.shape[1] % num_groups:
        raise ValueError(f"{a.shape[1]} channels do not split into {num_groups} groups")
    prod = a * b
    return prod.view(prod.shape[0], num_groups, prod.shape[1] // num_groups, *prod.shape[2:]).mean(dim=2)


def build_gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """Stereo group-wise correlation over integer disparities.

    ``vol[b, g, d, y, x] = mean_{c in g} left[b, c, y, x] * right[b, c, y, x - d]`` for ``x >= d``, else 0.

    Args:
        left, right: ``B x C x H x W``.
        max_disp: D, number of disparity levels (0 .. D-1).

    Returns:
        ``B x G x D x H x W``.

    Example:
        >>> build_gwc_volume(torch.ones(1, 8, 4, 6), torch.ones(1, 8, 4, 6), 3, 2)[0, :, :, 0, :].tolist()[0]
        [[1.0, 1.0, 1.0, 1.0, 1.0, 1.0], [0.0, 1.0, 1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0, 1.0, 1.0]]
    """
    dims: dict[str, int] = {}
    check_shape(left, ("B", "C", "H", "W"), "left", dims)
    check_shape(right, ("B", "C", "H", "W"), "right", dims)
    b, c, h, w = left.shape
    volume = left.new_zeros(b, num_groups, max_disp, h, w)
    for d in range(max_disp):
        if d >= w:
            break
        if d == 0:
            volume[:, :, 0] = groupwise_correlation(left, right, num_groups)
        else:
            volume[:, :, d, :, d:] = groupwise_correlation(left[..., d:], right[..., :-d], num_groups)
    return volume


class GroupCorrelation:
    """Group-wise correlation as a :class:`CostVolume` (no parameters)."""

    def __init__(self, num_groups: int):
        self.num_groups = num_groups

    def stereo(self, left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
        """``B x C x H x W`` pair -> ``B x G x D x H x W`` over disparities 0..D-1 (see :func:`build_gwc_volume`)."""
        return build_gwc_volume(left, right, max_disp, self.num_groups)

    def from_warped(self, ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        """``ref: B x C x H x W``, ``warped: B x C x D x H x W`` -> ``B x G x D x H x W``."""
        dims: dict[str, int] = {}
        check_shape(ref, ("B", "C", "H", "W"), "ref", dims)
        check_shape(warped, ("B", "C", "D", "H", "W"), "warped", dims)
        return groupwise_correlation(ref.unsqueeze(2), warped, self.num_groups)
