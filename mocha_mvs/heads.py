"""What the two heads (:mod:`mocha_mvs.stereo`, :mod:`mocha_mvs.mvs`) share: the config fields both
have, the output of a forward, the recorder that fixture tests read the intermediate stages from,
and the image-size rule.

* :class:`HeadConfig`: the fields both head configs have; each head's config subclasses it, sets
  its own defaults and adds its own fields.
* :class:`HeadOutput`: what ``forward`` returns, for either head.
* :class:`Recorder` (does nothing, the default) and :class:`DictRecorder` (keeps every stage): a
  forward reports its stages to ``recorder.record(name, value)``, so recording needs no branch in the
  algorithm.
* :func:`add_feature_stems`: the feature network, the two image stems and the matching descriptor
  both heads start with; :func:`require_multiple`: the config checks both make.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn as nn

from mocha_core.extractor import Feature, MatchingDescriptor, in_stem
from mocha_mvs.errors import MochaInputError

__all__ = ["DIVISOR", "HeadConfig", "HeadOutput", "Recorder", "DictRecorder", "NO_RECORDER", "add_feature_stems",
           "require_multiple"]

# The features go down to 1/32 of the image and back up (backbone strides, hourglass skips), so both
# heads need image sides divisible by 32 (the stereo head pads to it, the MVS head requires it).
DIVISOR = 32


@dataclass(frozen=True, kw_only=True)
class HeadConfig:
    """Architecture and inference settings both heads have (see ``configs/{stereo,mvs}/*.yaml``).

    ``head``: the head's name (checkpoints are loaded by it). ``backbone``: a
    :func:`mocha_core.backbones.build_backbone` name; ``backbone_channels``: the ``small`` backbone's
    widths (None: its defaults); ``freeze_backbone``: freeze its stages (the stem keeps training).
    ``match_channels``: width of the matching descriptors; ``stem2_channels``, ``stem4_channels``: the
    instance-normalised stems at 1/2 and 1/4. ``mca_windows``: N_s, the motif windows of MCA.
    ``hidden_dims``: recurrent state widths at (1/4, 1/8, 1/16). ``corr_levels``, ``corr_radius``: the
    lookup pyramid's levels and its taps either side. ``update``: ``"lstm"`` (MoCha's ConvLSTM) or
    ``"gru"`` (IGEV's ConvGRU); ``cell_aliasing``: the LSTM's upstream state aliasing
    (:class:`mocha_core.update.MultiLevelLSTMUpdate`). ``remp``: the Reconstruction Error Motif Penalty
    on the full-resolution estimate. ``iters``: the update iterations of a forward that does not say.
    ``notes``: free text.

    Fields without a default here get theirs from each head's config.
    """

    head: str
    backbone: str
    backbone_channels: tuple[int, ...] | None = None
    freeze_backbone: bool
    match_channels: int
    stem2_channels: int = 32
    stem4_channels: int
    mca_windows: int = 4
    hidden_dims: tuple[int, int, int] = (128, 128, 128)
    corr_levels: int = 2
    corr_radius: int = 4
    update: Literal["lstm", "gru"]
    cell_aliasing: bool
    remp: bool
    iters: int
    notes: str = ""

    @property
    def backbone_name(self) -> str:
        """The :func:`mocha_core.backbones.build_backbone` name the feature network is built from."""
        return self.backbone


@dataclass
class HeadOutput:
    """The result of a head's forward.

    Attributes:
        estimate: ``B x 1 x H x W``, the final estimate in the head's unit: disparity in pixels
            (stereo) or the normalised inverse-depth index in [0, 1], 0 = depth_max (MVS).
        initial: ``B x 1 x H x W``, the upsampled initial (soft-argmin) estimate; training only
            (``test_mode=False``), else None.
        iterations: the upsampled estimate after each update iteration, REMP applied to the last
            (which is ``estimate``); training only, else empty.
        depth: ``B x 1 x H x W`` depth (MVS), else None.
        confidence: ``B x 1 x H x W`` in [0, 1] (MVS), else None.
    """

    estimate: torch.Tensor
    initial: torch.Tensor | None = None
    iterations: list[torch.Tensor] = field(default_factory=list)
    depth: torch.Tensor | None = None
    confidence: torch.Tensor | None = None


class Recorder:
    """Receives a forward's intermediate stages by name; this one ignores them (the default).

    ``enabled`` tells a head whether anything listens, so that work done only to be recorded (e.g.
    upsampling every iteration, not only the last) is skipped otherwise.
    """

    enabled = False

    def record(self, name: str, value: torch.Tensor | Callable[[], torch.Tensor]) -> None:
        """Keep ``value`` under ``name``; a callable is called only by a recorder that keeps it (for
        values that cost work to make)."""

    def record_many(self, prefix: str, **values) -> None:
        """:meth:`record` each ``name=value`` as ``prefix + name``."""
        for name, value in values.items():
            self.record(prefix + name, value)

    def append(self, name: str, value: torch.Tensor, dim: int = 0) -> None:
        """Add one slice to ``name``, a stack along ``dim`` (the first call's) built one slice at a time,
        e.g. one view or one iteration per call."""


NO_RECORDER = Recorder()


class DictRecorder(Recorder):
    """Keeps every stage: ``values`` is name -> tensor (stacks built by :meth:`append` stacked).

    Example:
        >>> rec = DictRecorder()
        >>> rec.record("a", torch.zeros(2)); rec.append("b", torch.ones(3), dim=0); rec.append("b", torch.ones(3))
        >>> {k: tuple(v.shape) for k, v in rec.values.items()}
        {'a': (2,), 'b': (2, 3)}
    """

    enabled = True

    def __init__(self):
        self._values: dict[str, torch.Tensor] = {}
        self._stacks: dict[str, tuple[int, list[torch.Tensor]]] = {}

    def record(self, name: str, value) -> None:
        self._values[name] = value() if callable(value) else value

    def append(self, name: str, value: torch.Tensor, dim: int = 0) -> None:
        self._stacks.setdefault(name, (dim, []))[1].append(value)

    @property
    def values(self) -> dict[str, torch.Tensor]:
        stacked = {k: torch.stack(parts, dim) for k, (dim, parts) in self._stacks.items()}
        return {**self._values, **stacked}


def require_multiple(name: str, value: int, divisor: int, why: str) -> None:
    """Raise :class:`MochaInputError` unless ``value`` is a multiple of ``divisor``.

    >>> require_multiple("max_disp", 192, 32, "the hourglass halves D/4 three times")
    >>> require_multiple("max_disp", 100, 32, "the hourglass halves D/4 three times")
    Traceback (most recent call last):
    ...
    mocha_mvs.errors.MochaInputError: max_disp must be a multiple of 32 (the hourglass halves D/4 three times), got 100
    """
    if value % divisor:
        raise MochaInputError(f"{name} must be a multiple of {divisor} ({why}), got {value}")


def add_feature_stems(head: nn.Module, cfg: HeadConfig) -> tuple[tuple[int, int, int, int], int]:
    """Build the modules both heads start with, as ``head.feature`` (the multi-scale feature network
    ``cfg.backbone_name``), ``head.stem_2`` and ``head.stem_4`` (the image stems at 1/2 and 1/4) and
    ``head.match`` (the matching descriptor over the 1/4 features and stem); the attribute names are
    the state-dict prefixes of both upstream codes. Returns the feature widths at (1/4, 1/8, 1/16, 1/32)
    and the width of the 1/4 features concatenated with the 1/4 stem.
    """
    head.feature = Feature(cfg.backbone_name, backbone_channels=cfg.backbone_channels,
                           freeze_backbone=cfg.freeze_backbone)
    c4, c8, c16, c32 = head.feature.channels
    head.stem_2 = in_stem(3, cfg.stem2_channels)
    head.stem_4 = in_stem(cfg.stem2_channels, cfg.stem4_channels)
    head.match = MatchingDescriptor(c4 + cfg.stem4_channels, cfg.match_channels)
    return (c4, c8, c16, c32), c4 + cfg.stem4_channels
