"""Fusion modes, their consistency levels and the fixed defaults.

A source view is *consistent* with a reference pixel at a level ``(pixel, rel)`` when the
round trip reference -> source depth -> reference lands within ``pixel`` pixels of the start and
its depth within ``rel * depth`` of the reference depth. A pixel passes a level when at least
``min_views`` sources are consistent at it, and passes the geometric check when it passes any level.

* ``normal`` (MVSNet / IterMVS): one level, 1 px, 0.01 relative, >= 3 views.
* ``dynamic`` (D2HC-RMVSNet, MVSFormer++ ``dpcd``, IGEV-MVS): levels i = 2..10 with
  ``pixel = i / (4 * 10^t)``, ``rel = i / (1300 * 10^t)`` and ``min_views = i``, t fixed (0 by default:
  MVSFormer++'s ``dist_base = 1/4``, ``rel_diff_base = 1/1300``).
* ``igev``: the dynamic levels with IGEV-MVS's per-scan bisection of t on [-2, 2] (10 steps, keep the
  strictest t whose mean surviving-pixel fraction is >= 0.25; the 10th pass is the one written). It
  adapts the thresholds to the scan being evaluated, so it is offered for comparability only.

The depth written for a pixel is the mean of the reference depth and the reprojected depths of the
sources consistent at the loosest level (the last one), as all of these codes do. These defaults are
fixed in advance (the published values of the codes above) and never tuned on test scans.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MODES", "Level", "FusionConfig", "levels_for", "DYNAMIC_LEVELS", "DYNAMIC_PIXEL_BASE",
           "DYNAMIC_REL_BASE"]

MODES = ("normal", "dynamic", "igev")

# D2HC / MVSFormer++ / IGEV-MVS constants: level i allows i / 4 px and i / 1300 relative depth at t = 0.
DYNAMIC_PIXEL_BASE = 4.0
DYNAMIC_REL_BASE = 1300.0
DYNAMIC_LEVELS = tuple(range(2, 11))


@dataclass(frozen=True)
class Level:
    """One consistency level: thresholds (strict ``<``) and the number of consistent views needed."""

    pixel: float
    rel: float
    min_views: int


@dataclass(frozen=True)
class FusionConfig:
    """Everything that decides which pixels survive fusion.

    Attributes:
        mode: ``normal``, ``dynamic`` or ``igev``.
        pixel_thresh, rel_thresh, min_views: the single level of ``normal``.
        dynamic_t: the fixed t of ``dynamic`` (larger is stricter).
        conf_thresh: keep pixels with confidence > this where confidence maps are used; None
            disables the filter. ``igev`` never uses confidence (IGEV-MVS parses its ``--photo_thres``
            but does not apply it).
        num_src: use at most this many of the ranked sources in pair.txt (None: all listed).
        igev_target, igev_steps, igev_range: IGEV-MVS's bisection (fraction 0.25, 10 steps, [-2, 2]).
    """

    mode: str = "dynamic"
    pixel_thresh: float = 1.0
    rel_thresh: float = 0.01
    min_views: int = 3
    dynamic_t: float = 0.0
    conf_thresh: float | None = 0.3
    num_src: int | None = None
    igev_target: float = 0.25
    igev_steps: int = 10
    igev_range: tuple[float, float] = (-2.0, 2.0)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"fusion mode must be one of {MODES}, got {self.mode!r}")
        if not (self.pixel_thresh > 0 and self.rel_thresh > 0 and self.min_views >= 1):
            raise ValueError("pixel_thresh and rel_thresh must be positive and min_views >= 1")
        if self.num_src is not None and self.num_src < 1:
            raise ValueError(f"num_src must be >= 1, got {self.num_src}")

    @property
    def uses_confidence(self) -> bool:
        """Whether this configuration filters by confidence at all."""
        return self.conf_thresh is not None and self.mode != "igev"


def levels_for(config: FusionConfig, t: float | None = None) -> list[Level]:
    """The consistency levels of ``config``; ``t`` overrides ``dynamic_t`` (the bisection's current t).

    The thresholds are computed as IGEV-MVS does, ``i / (4 * 10**t)``, so that the reference and the
    fast path compare against the same float64 numbers.
    """
    if config.mode == "normal":
        return [Level(config.pixel_thresh, config.rel_thresh, config.min_views)]
    t = config.dynamic_t if t is None else t
    thre1, thre2 = DYNAMIC_PIXEL_BASE * 10.0**t, DYNAMIC_REL_BASE * 10.0**t
    return [Level(i / thre1, i / thre2, i) for i in DYNAMIC_LEVELS]
