"""Training losses of the two heads, as pure functions.

* MVS (IGEV-MVS ``sequence_loss``): L1 on the normalised inverse depth
  ``n = (1/d - 1/d_max) / (1/d_min - 1/d_max)`` (0 at ``d_max``, 1 at ``d_min``; the update runs in
  that space), for the upsampled initial estimate plus a gamma-weighted sum over the iterations.
* Stereo (MoCha-Stereo Eq. "losst", IGEV-Stereo code): Smooth-L1 on the upsampled initial disparity
  plus the gamma-weighted L1 of every iteration, on pixels with ``valid`` and ``|d_gt| < max_disp``.

Both use IGEV's adjusted decay ``gamma' = gamma ** (15 / (N - 1))``, so that N iterations decay from
last to first as much as 16 do with ``gamma``. Every term is a mean over the valid pixels of the whole
batch (upstream ``loss[valid].mean()``); a batch without a valid pixel gives a zero loss that still
carries the graph (a NaN would poison the weights, and DDP needs every rank to run backward).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mocha_core.checks import check_shape

__all__ = ["sequence_weights", "normalised_inverse_depth", "mvs_sequence_loss", "stereo_sequence_loss"]


def sequence_weights(n: int, gamma: float = 0.9) -> list[float]:
    """Weights of the ``n`` iteration outputs, first to last: ``gamma' ** (n - 1 - i)``.

    Example:
        >>> [round(w, 4) for w in sequence_weights(3, 0.9)]
        [0.2059, 0.4538, 1.0]
    """
    if n < 1:
        raise ValueError(f"need at least one prediction, got {n}")
    if n == 1:
        return [1.0]
    g = gamma ** (15.0 / (n - 1))
    return [g ** (n - 1 - i) for i in range(n)]


def normalised_inverse_depth(depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor) -> torch.Tensor:
    """Map depth to ``n`` in [0, 1] (0 at ``depth_max``, 1 at ``depth_min``); invalid (0) depth gives 0.

    Args:
        depth: ``B x 1 x H x W`` (0 = invalid).
        depth_min, depth_max: ``B``.

    Returns:
        ``B x 1 x H x W``.

    Example:
        >>> normalised_inverse_depth(torch.tensor([500.0, 1000.0]).view(2, 1, 1, 1),
        ...                          torch.tensor([500.0, 500.0]), torch.tensor([1000.0, 1000.0])).flatten()
        tensor([1., 0.])
    """
    dims: dict[str, int] = {}
    check_shape(depth, ("B", 1, "H", "W"), "depth", dims)
    check_shape(depth_min, ("B",), "depth_min", dims)
    check_shape(depth_max, ("B",), "depth_max", dims)
    inv_far = 1.0 / depth_max.view(-1, 1, 1, 1)
    inv_near = 1.0 / depth_min.view(-1, 1, 1, 1)
    inv_depth = torch.where(depth > 0, 1.0 / depth.clamp_min(1e-12), inv_far)
    return (inv_depth - inv_far) / (inv_near - inv_far)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    count = mask.sum()
    return torch.where(mask, values, torch.zeros_like(values)).sum() / count.clamp_min(1)


def mvs_sequence_loss(init: torch.Tensor, preds: list[torch.Tensor], gt: torch.Tensor, mask: torch.Tensor,
                      gamma: float = 0.9) -> tuple[torch.Tensor, dict[str, float]]:
    """IGEV-MVS loss on normalised inverse depth.

    Args:
        init: ``B x 1 x H x W`` upsampled initial estimate (normalised inverse depth).
        preds: N tensors ``B x 1 x H x W``, first to last iteration.
        gt: ``B x 1 x H x W`` normalised inverse depth of the GT (:func:`normalised_inverse_depth`).
        mask: ``B x 1 x H x W`` bool, valid GT.
        gamma: decay (adjusted to N as in the module docstring).

    Returns:
        the scalar loss and floats ``{"loss_init", "loss_seq", "n_valid"}`` for logging.

    Example:
        >>> gt = torch.full((1, 1, 2, 2), 0.5); m = torch.ones(1, 1, 2, 2, dtype=torch.bool)
        >>> float(mvs_sequence_loss(gt + 0.1, [gt], gt, m)[0])  # doctest: +ELLIPSIS
        0.1000...
    """
    dims: dict[str, int] = {}
    check_shape(init, ("B", 1, "H", "W"), "init", dims)
    check_shape(gt, ("B", 1, "H", "W"), "gt", dims)
    check_shape(mask, ("B", 1, "H", "W"), "mask", dims)
    mask = mask.bool()
    loss_init = _masked_mean((init.float() - gt).abs(), mask)
    loss_seq = _sequence_l1(preds, gt, mask, gamma, dims)
    loss = loss_init + loss_seq
    return loss, {"loss_init": float(loss_init.detach()), "loss_seq": float(loss_seq.detach()),
                  "n_valid": float(mask.sum())}


def _sequence_l1(preds: list[torch.Tensor], gt: torch.Tensor, mask: torch.Tensor, gamma: float,
                 dims: dict[str, int]) -> torch.Tensor:
    """Gamma-weighted masked L1 over the iterations' predictions (both heads' sequence term)."""
    loss = gt.new_zeros((), dtype=torch.float32)
    for w, p in zip(sequence_weights(len(preds), gamma), preds, strict=True):
        check_shape(p, ("B", 1, "H", "W"), "preds[i]", dims)
        loss = loss + w * _masked_mean((p.float() - gt).abs(), mask)
    return loss


def stereo_sequence_loss(init: torch.Tensor, preds: list[torch.Tensor], gt: torch.Tensor, valid: torch.Tensor,
                         gamma: float = 0.9, max_disp: float = 192.0) -> tuple[torch.Tensor, dict[str, float]]:
    """MoCha-Stereo loss: Smooth-L1 on the initial disparity plus the weighted L1 sequence loss.

    Args:
        init: ``B x 1 x H x W`` upsampled initial disparity (px).
        preds: N tensors ``B x 1 x H x W`` (px), first to last iteration (REMP only in the last).
        gt: ``B x 1 x H x W`` GT disparity (px, positive, left-referenced).
        valid: ``B x 1 x H x W`` bool or float (upstream thresholds at 0.5).
        gamma: decay; max_disp: pixels with ``|gt| >= max_disp`` are ignored (upstream 192).

    Returns:
        the scalar loss and floats ``{"loss_init", "loss_seq", "n_valid"}``.

    Example:
        >>> gt = torch.full((1, 1, 2, 2), 10.0); v = torch.ones(1, 1, 2, 2)
        >>> float(stereo_sequence_loss(gt + 2, [gt + 1], gt, v)[0])  # Smooth-L1(2) = 1.5, L1 = 1
        2.5
    """
    dims: dict[str, int] = {}
    check_shape(init, ("B", 1, "H", "W"), "init", dims)
    check_shape(gt, ("B", 1, "H", "W"), "gt", dims)
    check_shape(valid, ("B", 1, "H", "W"), "valid", dims)
    mask = (valid.float() >= 0.5) & torch.isfinite(gt) & (gt.abs() < max_disp)
    gt = torch.where(mask, gt, torch.zeros_like(gt))
    loss_init = _masked_mean(F.smooth_l1_loss(init.float(), gt, reduction="none"), mask)
    loss_seq = _sequence_l1(preds, gt, mask, gamma, dims)
    loss = loss_init + loss_seq
    return loss, {"loss_init": float(loss_init.detach()), "loss_seq": float(loss_seq.detach()),
                  "n_valid": float(mask.sum())}
