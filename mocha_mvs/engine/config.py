"""The training config: one frozen dataclass tree, loaded with :func:`mocha_mvs.config.load_config`.

``model_config`` names the head's own YAML (``configs/stereo/*.yaml`` or ``configs/mvs/*.yaml``;
relative paths are tried next to the training config first, then from the working directory) and
``model`` overrides its keys, so ``model.iters=4`` works on the command line like any other key.
The resolved config (with the head's config expanded into ``model``) is what checkpoints carry.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Literal

from mocha_mvs.data.blendedmvs import BlendedMVSLayout
from mocha_mvs.data.dtu import DTUTrainLayout
from mocha_mvs.data.stereo_datasets import AugmentConfig

__all__ = ["TrainConfig", "DataConfig", "OptimConfig", "resolve_model_config_path"]


@dataclass(frozen=True)
class DataConfig:
    """Where the data are and how items are drawn.

    ``kind``: ``dtu`` (MVS, :class:`~mocha_mvs.data.dtu.DTUTrainDataset` through ``layout``),
    ``blendedmvs`` (MVS, :class:`~mocha_mvs.data.blendedmvs.BlendedMVSDataset` through ``blendedmvs``)
    or a stereo kind of :data:`mocha_mvs.data.stereo_datasets.STEREO_KINDS`. ``train_scans`` /
    ``val_scans``: DTU scan numbers (empty: the standard splits), BlendedMVS PIDs (empty: the list
    files ``blendedmvs.train_list`` / ``val_list``), synthetic-stereo scans (empty: all) or Middlebury
    scene names. ``val_root``: validation root when it differs from ``root``.
    ``crop`` / ``val_crop`` (MVS): ``[H, W]``, multiples of 32, or empty for full images; training items
    are random crops (one offset for all views of an item), validation items the centre crop.
    """

    kind: str = "dtu"
    root: str = ""
    val_root: str = ""
    split: str = "training"
    val_split: str = ""
    train_scans: tuple[Any, ...] = ()
    val_scans: tuple[Any, ...] = ()
    layout: DTUTrainLayout = field(default_factory=DTUTrainLayout)
    blendedmvs: BlendedMVSLayout = field(default_factory=BlendedMVSLayout)
    num_views: int = 5
    lights: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
    val_lights: tuple[int, ...] = (3,)
    robust: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    num_workers: int = 4
    val_max_items: int = 0  # 0 = the whole validation set
    crop: tuple[int, ...] = ()
    val_crop: tuple[int, ...] = ()


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + OneCycle (linear anneal, no momentum cycling), stepped once per optimizer step.

    ``total_steps = steps + extra_steps`` as upstream (``num_steps + 100``), so the last step does not
    hit the schedule's end.
    """

    lr: float = 2e-4
    weight_decay: float = 1e-5
    eps: float = 1e-8
    clip_grad: float = 1.0
    pct_start: float = 0.01
    extra_steps: int = 100


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; see ``configs/mvs/dtu.yaml`` for the DTU recipe.

    ``precision``: ``mixed`` = fp16 autocast with one persistent GradScaler on CUDA, bf16 autocast on
    the CPU with the 3-D convolutions kept in float32 (``mocha_core.layers.Conv3d``: oneDNN's bf16
    Conv3d backward is broken on some CPUs, docs/TRAINING.md); ``fp32`` = none. Whatever the
    precision, a step whose gradients are not all finite is skipped (weights and optimizer moments
    untouched, counted as ``skipped_steps``); ``max_consecutive_skips`` such steps in a row stop the
    run with a one-line error. ``freeze_bn``: ``bn2d`` puts every BatchNorm2d in eval mode (upstream's
    ``freeze_bn``: the backbone and 2-D encoders keep their statistics), ``all`` also the 3-D ones
    (batch-size independent), ``none`` trains them all; ``auto`` (default) is ``bn2d`` when the run
    starts from weights (``init_checkpoint``) and ``none`` from scratch, and is resolved once, into the
    config that checkpoints carry. Frozen statistics of a freshly initialised network are mean 0 and
    variance 1 whatever the activations are, so every BatchNorm2d would be a fixed affine map and the
    2-D networks would train without normalisation (measured: the tiny MVS head then learns matching
    about half as fast, docs/TRAINING.md). ``sync_bn``: SyncBatchNorm under multi-GPU DDP
    (CUDA only; CPU/gloo DDP keeps per-process statistics); ``freeze_bn`` applies to the converted
    layers as to the BatchNorms they replaced. ``dist_timeout_min``: under DDP, how long a rank waits in
    any collective (gradient all-reduce, barrier, the validation gather) before the run fails instead of
    hanging; it must cover rank 0's checkpoint writes. ``deterministic``: deterministic algorithms,
    strict on the CPU (an op without a deterministic kernel is an error) and best effort on CUDA (such
    ops warn: grid sampling's backward has none). ``steps`` counts optimizer steps; ``batch_size`` is
    per process.
    """

    head: Literal["mocha_stereo", "mocha_mvs"] = "mocha_mvs"
    model_config: str = ""
    model: dict[str, Any] = field(default_factory=dict)
    init_checkpoint: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    steps: int = 1000
    batch_size: int = 2
    train_iters: int = 22
    val_iters: int = 32
    loss_gamma: float = 0.9
    max_disp: float = 192.0
    precision: Literal["fp32", "mixed"] = "mixed"
    max_consecutive_skips: int = 20
    freeze_bn: Literal["auto", "bn2d", "all", "none"] = "auto"
    sync_bn: bool = True
    seed: int = 0
    deterministic: bool = False
    device: str = "auto"
    dist_timeout_min: float = 30.0
    threads: int = 0
    out_dir: str = "runs/train"
    ckpt_every: int = 1000
    keep_last: int = 3
    val_every: int = 1000
    val_at_start: bool = True
    log_every: int = 10
    image_every: int = 500
    tensorboard: bool = True
    progress: bool = True


def resolve_model_config_path(model_config: str, train_config_path: str | None) -> str:
    """The head config file: relative paths next to the training config first, then the cwd."""
    if not model_config or os.path.isabs(model_config):
        return model_config
    if train_config_path:
        beside = os.path.join(os.path.dirname(os.path.abspath(train_config_path)), model_config)
        if os.path.isfile(beside):
            return beside
    return model_config
