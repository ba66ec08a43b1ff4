"""Which BatchNorm layers train: ``freeze_batchnorm(model, "bn2d" | "all" | "none")`` and a SyncBatchNorm
conversion that keeps the answer.

:class:`torch.nn.SyncBatchNorm` accepts any input rank, so after
``torch.nn.SyncBatchNorm.convert_sync_batchnorm`` nothing tells a former ``BatchNorm2d`` from a former
``BatchNorm3d``, and a rule "freeze the 2-D BatchNorms" silently freezes nothing. :func:`convert_sync_batchnorm`
records the class each layer had (``bn_origin``), and :func:`batchnorm_origin` reads it back.
"""

from __future__ import annotations

from torch import nn

__all__ = ["FREEZE_MODES", "ORIGIN_ATTR", "batchnorm_origin", "convert_sync_batchnorm", "freeze_batchnorm"]

FREEZE_MODES = ("bn2d", "all", "none")
_BN = nn.modules.batchnorm._BatchNorm
ORIGIN_ATTR = "bn_origin"


def batchnorm_origin(module: nn.Module) -> type[nn.Module] | None:
    """The BatchNorm class a layer is or was before a SyncBatchNorm conversion; ``None`` for other modules.

    Raises:
        ValueError: a SyncBatchNorm that :func:`convert_sync_batchnorm` did not make (its
            dimensionality is unknown).
    """
    if isinstance(module, nn.SyncBatchNorm):
        origin = getattr(module, ORIGIN_ATTR, None)
        if origin is None:
            raise ValueError("a SyncBatchNorm not made by mocha_core.batchnorm.convert_sync_batchnorm: which "
                             "BatchNorm it replaced is unknown")
        return origin
    return type(module) if isinstance(module, _BN) else None


def convert_sync_batchnorm(model: nn.Module, process_group=None) -> nn.Module:
    """``torch.nn.SyncBatchNorm.convert_sync_batchnorm`` that records each layer's former class.

    Needs no process group (the layers only synchronise in training forwards under one).
    """
    origins = {name: type(m) for name, m in model.named_modules() if isinstance(m, _BN)
               and not isinstance(m, nn.SyncBatchNorm)}
    converted = nn.SyncBatchNorm.convert_sync_batchnorm(model, process_group)
    for name, cls in origins.items():
        setattr(converted.get_submodule(name), ORIGIN_ATTR, cls)
    return converted


def freeze_batchnorm(model: nn.Module, mode: str) -> None:
    """Put BatchNorm layers in eval mode (after ``model.train()``): ``bn2d`` every BatchNorm2d, also one
    converted to SyncBatchNorm (upstream's ``freeze_bn``; the 3-D ones keep training), ``all`` every
    BatchNorm, ``none`` none.

    Example:
        >>> net = convert_sync_batchnorm(nn.Sequential(nn.BatchNorm2d(2), nn.BatchNorm3d(2)))
        >>> freeze_batchnorm(net.train(), "bn2d")
        >>> [m.training for m in net]
        [False, True]
    """
    if mode not in FREEZE_MODES:
        raise ValueError(f"freeze_bn {mode!r}: expected one of {', '.join(FREEZE_MODES)} ('auto' is resolved "
                         "by the trainer's resolve_freeze_bn)")
    if mode == "none":
        return
    for m in model.modules():
        if mode == "all" and isinstance(m, _BN):
            m.eval()
        elif mode == "bn2d" and isinstance(m, _BN) and issubclass(batchnorm_origin(m), nn.BatchNorm2d):
            m.eval()
