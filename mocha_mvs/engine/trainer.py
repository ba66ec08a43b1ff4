"""One trainer for both heads: ``train(config_path, overrides, resume)``, called by ``mocha train`` and
``train_dtu.py``.

Fixes the public trainers' defects on purpose (``../shared/specs/mvs_codebases_and_dtu.md`` §1.6):
OneCycle is stepped once per optimizer step (IGEV-MVS steps it per epoch, so its LR never leaves
warm-up), the GradScaler is created once and checkpointed (IGEV-MVS re-creates it each step, resetting
the scale to 65536), and devices come from torchrun's ``LOCAL_RANK`` (no hard-coded ids).

Order of work: resolve the config, the head, the datasets, the output folder and any checkpoint to
resume or initialise from, so that every input error is raised before the first step and before
anything is written; then train. Under DDP every rank does the same checks; only rank 0 logs,
validates and writes.

Outputs in ``out_dir``: ``config.yaml`` (the resolved config), ``metrics.jsonl`` (one line per step:
``{"step", "loss", "lr", "grad_norm", ..., "skipped", "skipped_steps", "step_s", "data_s"}``:
``skipped`` whether the step's update was dropped for a non-finite gradient, ``skipped_steps`` the
run's count so far, ``step_s`` the step's forward, backward and update, ``data_s`` the wait for its
batch; validation lines carry ``"val"``), TensorBoard events in ``tb/``, and ``checkpoints/``
(``mocha_mvs.engine.checkpoint``; the train state carries ``skipped_steps`` and the current run of
consecutive skips, so a resumed run counts on as the uninterrupted one).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time

import torch

from mocha_core.batchnorm import freeze_batchnorm
from mocha_mvs.config import apply_overrides, config_from_dict, config_to_dict, load_config
from mocha_mvs.device import autocast_context
from mocha_mvs.engine import checkpoint as ck
from mocha_mvs.engine.config import TrainConfig, resolve_model_config_path
from mocha_mvs.engine.distributed import (
    DistContext,
    ResumableDistributedSampler,
    all_reduce_mean,
    barrier,
    broadcast_from_main,
    gather_to_main,
    setup_distributed,
    teardown_distributed,
    wrap_model,
)
from mocha_mvs.engine.tasks import finite_or_none, make_task
from mocha_mvs.errors import MochaFormatError, MochaInputError, MochaTrainingError

__all__ = ["train", "prepare", "freeze_batchnorm", "resolve_freeze_bn", "validate_model", "in_item_order",
           "first_nonfinite_grad"]

# Keys a resumed run may change; everything else must match the checkpoint (architecture, data, optimiser).
RESUMABLE_OVERRIDES = ("steps", "out_dir", "ckpt_every", "keep_last", "val_every", "log_every", "image_every",
                       "tensorboard", "progress", "threads", "device", "dist_timeout_min", "max_consecutive_skips",
                       "data.num_workers", "data.root", "data.val_root", "data.val_max_items")


def resolve_freeze_bn(cfg: TrainConfig) -> str:
    """``freeze_bn: auto`` -> ``bn2d`` when starting from weights, ``none`` from scratch (see TrainConfig)."""
    if cfg.freeze_bn != "auto":
        return cfg.freeze_bn
    return "bn2d" if cfg.init_checkpoint else "none"


class _Run:
    """Everything prepared before the first step (see :func:`prepare`)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and k != "model":
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _resumed_config(folder: str, overrides: list[str]) -> tuple[TrainConfig, dict, str]:
    """The config a checkpoint carries, with the user's overrides: only :data:`RESUMABLE_OVERRIDES` may
    change a value (repeating the original command line with ``--resume`` is fine)."""
    state, model_file = ck.read_train_state(folder)
    saved = config_from_dict(TrainConfig, state["config"], f"{folder} (embedded training config)")
    new = apply_overrides(TrainConfig, saved, overrides)
    old_flat, new_flat = _flatten(config_to_dict(saved)), _flatten(config_to_dict(new))
    changed = [k for k in new_flat if new_flat[k] != old_flat.get(k) and k not in RESUMABLE_OVERRIDES]
    if changed:
        raise MochaInputError(f"--resume {folder}: {changed[0]} = {new_flat[changed[0]]!r} differs from the "
                              f"checkpoint's {old_flat.get(changed[0])!r}; a resumed run may change only "
                              f"{', '.join(RESUMABLE_OVERRIDES)}")
    return new, state, model_file


def prepare(config_path: str | None, overrides: list[str] | None = None, resume: str | None = None,
            ctx: DistContext | None = None) -> _Run:
    """Resolve and check everything; raises :class:`MochaError` on bad input, writes nothing.

    ``resume``: a checkpoint folder, or ``"latest"`` (the newest complete one in ``out_dir`` of
    ``config_path`` + ``overrides``; a fresh start when there is none yet).
    """
    overrides = list(overrides or [])
    state = model_file = None
    given = load_config(TrainConfig, config_path, overrides) if config_path is not None else None
    if resume == "latest":
        if given is None:
            raise MochaInputError("--resume without a checkpoint folder needs --config (to find out_dir)")
        resume = ck.latest_checkpoint(given.out_dir)
    if resume is not None:
        cfg, state, model_file = _resumed_config(resume, overrides)
        if given is not None and given.head != cfg.head:
            raise MochaFormatError(resume, f"is a {cfg.head!r} training checkpoint, the config {config_path} "
                                           f"trains {given.head!r}")
        model_cfg_path = ""
    else:
        if given is None:
            raise MochaInputError("mocha train needs --config (or --resume CHECKPOINT)")
        cfg = given
        model_cfg_path = resolve_model_config_path(cfg.model_config, config_path)
    if cfg.steps < 1 or cfg.batch_size < 1:
        raise MochaInputError(f"steps and batch_size must be >= 1, got {cfg.steps} and {cfg.batch_size}")
    if cfg.max_consecutive_skips < 1:
        raise MochaInputError(f"max_consecutive_skips must be >= 1, got {cfg.max_consecutive_skips}")
    if not cfg.dist_timeout_min > 0:
        raise MochaInputError(f"dist_timeout_min must be > 0 minutes, got {cfg.dist_timeout_min}")
    ctx = ctx or setup_distributed(cfg.device, timeout_min=cfg.dist_timeout_min)
    source = f"{resume} (its training config)" if resume is not None else str(config_path)
    task = make_task(cfg, model_cfg_path, source)
    # The resolved config carries the full head config, so a checkpoint never depends on other files.
    cfg = config_from_dict(TrainConfig, {**config_to_dict(cfg), "model": task.resolved_model_dict(),
                                         "model_config": "", "freeze_bn": resolve_freeze_bn(cfg)},
                           "<resolved config>")
    train_ds, val_ds = task.datasets()
    if len(train_ds) < cfg.batch_size * ctx.world_size:
        raise MochaInputError(f"{cfg.data.root}: {len(train_ds)} training items, fewer than one batch of "
                              f"{cfg.batch_size} x {ctx.world_size} processes")
    if len(val_ds) == 0:
        raise MochaInputError(f"{cfg.data.val_root or cfg.data.root}: no validation items")
    if state is None and ck.list_checkpoints(cfg.out_dir):
        raise MochaInputError(f"{cfg.out_dir} already holds checkpoints of a run; pass --resume to continue it "
                              "or choose another out_dir (nothing was overwritten)")
    init_state = None
    if cfg.init_checkpoint and state is None:
        from mocha_mvs.checkpoints import read_checkpoint

        init_state, head, _, _ = read_checkpoint(cfg.init_checkpoint)
        if head != task.head:
            raise MochaFormatError(cfg.init_checkpoint, f"is a {head!r} checkpoint, this run trains {task.head!r}")
    if state is not None:
        from mocha_mvs.checkpoints import read_checkpoint

        weights, head, _, _ = read_checkpoint(model_file)
        if head != task.head:
            raise MochaFormatError(model_file, f"is a {head!r} checkpoint, this run trains {task.head!r}")
        init_state = weights
    return _Run(cfg=cfg, task=task, ctx=ctx, train_ds=train_ds, val_ds=val_ds, state=state, init_state=init_state,
                resume_folder=resume)


def _autocast_factory(cfg: TrainConfig, device: torch.device):
    if cfg.precision == "fp32":
        return contextlib.nullcontext
    precision = "fp16" if device.type == "cuda" else "bf16"  # ``mixed``: see TrainConfig
    return lambda: autocast_context(precision, device)


class _Logger:
    """Rank-0 outputs: metrics.jsonl, TensorBoard (optional dependency) and the tqdm bar."""

    def __init__(self, run: _Run, start_step: int):
        cfg = run.cfg
        self.enabled = run.ctx.is_main
        self.path = os.path.join(cfg.out_dir, "metrics.jsonl")
        self.tb = None
        self.bar = None
        if not self.enabled:
            return
        from mocha_mvs.io.atomic import atomic_open

        os.makedirs(cfg.out_dir, exist_ok=True)
        # A resumed run drops what the interrupted one logged after its checkpoint, so the log reads
        # like one uninterrupted run.
        kept = []
        if start_step > 0 and os.path.isfile(self.path):
            with open(self.path) as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut by the kill
                    if rec.get("step", 0) <= start_step:
                        kept.append(line if line.endswith("\n") else line + "\n")
        with atomic_open(self.path, "w") as f:
            f.writelines(kept)
        self.file = open(self.path, "a")  # noqa: SIM115 - an append-only log kept open for the run
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                print("mocha train: tensorboard is not installed (pip install tensorboard); scalars go to "
                      f"{self.path} only")
            else:
                self.tb = SummaryWriter(os.path.join(cfg.out_dir, "tb"), purge_step=start_step or None)
        if cfg.progress:
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.steps, initial=start_step, desc=f"train {run.task.head}", unit="step",
                            dynamic_ncols=True)

    def record(self, rec: dict) -> None:
        if self.enabled:
            self.file.write(json.dumps(rec) + "\n")
            self.file.flush()

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        if self.tb is not None:
            for k, v in values.items():
                if v is not None and math.isfinite(v):
                    self.tb.add_scalar(f"{prefix}/{k}", v, step)

    def images(self, images: dict, step: int) -> None:
        if self.tb is not None:
            for k, v in images.items():
                self.tb.add_image(f"train/{k}", v, step)  # 1 x H x W in [0, 1]

    def close(self) -> None:
        if self.enabled:
            self.file.close()
            if self.tb is not None:
                self.tb.close()
            if self.bar is not None:
                self.bar.close()


def _loader(ds, sampler, batch_size: int, num_workers: int, seed: int, drop_last: bool):
    g = torch.Generator()
    g.manual_seed(seed)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                                       drop_last=drop_last, pin_memory=torch.cuda.is_available(), generator=g,
                                       persistent_workers=False)


def _val_loader(run: _Run, indices: list[int]):
    return torch.utils.data.DataLoader(torch.utils.data.Subset(run.val_ds, indices), batch_size=1, shuffle=False,
                                       num_workers=min(2, run.cfg.data.num_workers))


def validate_model(run: _Run, model: torch.nn.Module, autocast) -> dict:
    """The validation metrics of ``model`` (in eval mode) on every rank.

    Under DDP rank r validates items r, r + world, ...; rank 0 puts the ranks' per-item records back in
    item order and summarises them, so the metrics are those of one process validating every item
    (medians included), and broadcasts them. One process validates as :meth:`Task.validate` does.
    """
    ctx, task = run.ctx, run.task
    n = len(run.val_ds)
    indices = list(range(min(n, run.cfg.data.val_max_items) if run.cfg.data.val_max_items else n))
    if not ctx.distributed:
        return task.validate(model, _val_loader(run, indices), ctx.device, autocast)
    mine = indices[ctx.rank::ctx.world_size]
    items = task.validation_items(model, _val_loader(run, mine), ctx.device, autocast)
    shards = gather_to_main(list(zip(mine, items)), ctx)
    metrics = task.summarise(in_item_order(shards)) if ctx.is_main else None
    return broadcast_from_main(metrics, ctx)


def in_item_order(shards: list[list[tuple[int, object]]]) -> list:
    """The records of the ranks' ``(item index, record)`` shards, in item order."""
    return [record for _, record in sorted((pair for shard in shards for pair in shard), key=lambda pair: pair[0])]


def _collate_safe(item: dict) -> dict:
    return {k: v for k, v in item.items() if k != "meta"}


class _NoMeta(torch.utils.data.Dataset):
    """The default collate cannot stack the per-item ``meta`` dicts of mixed types; training needs none."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        return _collate_safe(self.ds[i])

    def set_epoch(self, epoch: int) -> None:
        self.ds.set_epoch(epoch)


def first_nonfinite_grad(model: torch.nn.Module) -> str | None:
    """The name of the first parameter (in ``named_parameters`` order) whose gradient holds a NaN or an
    infinity, or None. Only called once a step has been found non-finite, for the error message."""
    for name, p in model.named_parameters():
        if p.grad is not None and not bool(torch.isfinite(p.grad).all()):
            return name.removeprefix("module.")  # DDP's wrapper prefix
    return None


def _pooled_mean_factor(n_valid: float, ctx: DistContext) -> float:
    """What turns this rank's loss into its share of the loss of the whole (all ranks') batch.

    Every term of both heads' losses is a mean over the batch's valid pixels (upstream's
    ``loss[valid].mean()``), and DDP averages the ranks' gradients: unscaled, a rank with few valid
    pixels would weigh each of them more than one process with the doubled batch does. Scaled by
    ``n_valid / mean n_valid``, the averaged gradient is that of the pooled mean over all ranks' pixels.
    """
    mean = float(all_reduce_mean(torch.tensor(float(n_valid), dtype=torch.float64), ctx))
    return n_valid / mean if mean > 0 else 1.0


def train(config_path: str | None, overrides: list[str] | None = None, resume: str | None = None) -> dict:
    """Train (or resume) a run; returns ``{"step", "best", "last_val", "out_dir"}``.

    Args:
        config_path: training YAML (``configs/mvs/dtu.yaml``, ``configs/instant/*.yaml``).
        overrides: ``key=value`` changes (dotted keys for sections: ``optim.lr=1e-4``, ``model.iters=8``).
        resume: a checkpoint folder, or ``"latest"`` for the newest one in ``out_dir``.
    """
    run = prepare(config_path, overrides, resume)
    # The deterministic-algorithms switch is process-wide: a caller (a test session) gets its own back.
    previous = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    try:
        return _train(run)
    finally:
        torch.use_deterministic_algorithms(previous[0], warn_only=previous[1])
        teardown_distributed(run.ctx)


def _train(run: _Run) -> dict:
    cfg, ctx, task = run.cfg, run.ctx, run.task
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    if cfg.deterministic:
        if ctx.device.type == "cuda":
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.backends.cudnn.benchmark = False
        # Strict on the CPU, where every op the heads use has a deterministic kernel, so an exact repeat
        # (a resumed run's losses) cannot rest on a warning nobody reads. CUDA has none for some
        # backward passes (grid sampling): there such ops warn and the run is best effort.
        torch.use_deterministic_algorithms(True, warn_only=ctx.device.type == "cuda")
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = task.build_model()
    if run.init_state is not None:
        from mocha_mvs.checkpoints import load_state_strict

        load_state_strict(model, run.init_state, run.resume_folder or cfg.init_checkpoint)
    model.to(ctx.device)
    ddp_model = wrap_model(model, ctx, cfg.sync_bn)
    params = [p for p in ddp_model.parameters() if p.requires_grad]
    buffers = list(model.buffers())
    opt = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, eps=cfg.optim.eps)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.optim.lr, total_steps=cfg.steps + cfg.optim.extra_steps,
                                                pct_start=cfg.optim.pct_start, cycle_momentum=False,
                                                anneal_strategy="linear")
    # One scaler for the whole run (fp16 on CUDA only; bf16 needs none).
    scaler = torch.amp.GradScaler("cuda", enabled=cfg.precision == "mixed" and ctx.device.type == "cuda")
    autocast = _autocast_factory(cfg, ctx.device)
    step, best = 0, None
    skipped_steps = consecutive_skips = 0  # steps not applied for a non-finite gradient (the guard below)
    # step_s in metrics.jsonl is the step's own time: on CUDA the queued kernels are waited for.
    device_sync = (lambda: torch.cuda.synchronize(ctx.device)) if ctx.device.type == "cuda" else None
    if run.state is not None:
        s = run.state
        opt.load_state_dict(s["optimizer"])
        sched.load_state_dict(s["scheduler"])
        if s.get("scaler"):
            scaler.load_state_dict(s["scaler"])
        ck.set_rng_state(s["rng"])
        step, best = int(s["step"]), s.get("best")
        skipped_steps, consecutive_skips = int(s.get("skipped_steps", 0)), int(s.get("consecutive_skips", 0))

    train_ds = _NoMeta(run.train_ds)
    sampler = ResumableDistributedSampler(train_ds, ctx, shuffle=True, seed=cfg.seed)
    per_epoch = len(sampler) // cfg.batch_size
    logger = _Logger(run, step)
    if ctx.is_main:
        import yaml

        from mocha_mvs.io.atomic import atomic_open

        with atomic_open(os.path.join(cfg.out_dir, "config.yaml"), "w") as f:
            yaml.safe_dump(config_to_dict(cfg), f, sort_keys=False)

    def state_dict(last_val) -> dict:
        return {"format": ck.STATE_FORMAT, "step": step, "epoch": step // per_epoch, "head": task.head,
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict() if scaler.is_enabled() else {}, "rng": ck.rng_state(),
                "best": best, "last_val": last_val, "skipped_steps": skipped_steps,
                "consecutive_skips": consecutive_skips, "config": config_to_dict(cfg)}

    def validate() -> dict:
        nonlocal best
        model.eval()
        t0 = time.time()
        metrics = finite_or_none(validate_model(run, model, autocast))
        if ctx.is_main:
            logger.record({"step": step, "val": metrics, "val_s": round(time.time() - t0, 3)})
            logger.scalars("val", metrics, step)
            value = metrics.get(task.primary_metric)
            if value is not None and (best is None or value < best["value"]):
                best = {"metric": task.primary_metric, "value": value, "step": step}
                ck.update_best(cfg.out_dir, model, state_dict(metrics))
        barrier(ctx)
        return metrics

    last_val = run.state.get("last_val") if run.state is not None else None
    if step == 0 and cfg.val_every > 0 and cfg.val_at_start:
        last_val = validate()  # the untrained baseline, so the log shows what training bought
    t_last = time.time()
    epoch = step // per_epoch
    while step < cfg.steps:
        sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        sampler.set_start((step - epoch * per_epoch) * cfg.batch_size)
        loader = _loader(train_ds, sampler, cfg.batch_size, cfg.data.num_workers, cfg.seed + epoch, True)
        t_wait = time.perf_counter()
        for batch in loader:
            t_step = time.perf_counter()
            data_s = t_step - t_wait
            ddp_model.train()
            freeze_batchnorm(ddp_model, cfg.freeze_bn)
            # BatchNorm's running statistics change in the forward; a skipped step puts them back, so
            # that it leaves the whole model as it was (a non-finite forward would poison them).
            buffers_before = [b.detach().clone() for b in buffers]
            with autocast():
                loss, scalars, vis = task.loss(ddp_model, batch, ctx.device)
            if ctx.distributed:
                loss = loss * _pooled_mean_factor(scalars["n_valid"], ctx)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
            # The guard (docs/TRAINING.md, "Mixed precision and non-finite gradients"): one norm over
            # every gradient, after unscaling and before clipping, is non-finite exactly when some
            # gradient is. Such a step
            # is skipped as the GradScaler skips one: no optimizer step, so the weights and AdamW's
            # moments stay as they were, and the BatchNorm statistics are put back. clip_grad_norm_ is
            # this same norm and clip (torch >= 2.6), so a run with finite gradients is bit for bit what
            # it was without the guard. Under DDP the gradients are all-reduced already, so every rank
            # decides the same.
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in params if p.grad is not None])
            mean_loss = float(all_reduce_mean(loss.detach().float(), ctx))
            finite = bool(torch.isfinite(grad_norm)) and math.isfinite(mean_loss)
            if finite:
                torch.nn.utils.clip_grads_with_norm_(params, cfg.optim.clip_grad, grad_norm)
                scaler.step(opt)
                consecutive_skips = 0
            else:
                with torch.no_grad():
                    for b, before in zip(buffers, buffers_before):
                        b.copy_(before)
                skipped_steps += 1
                consecutive_skips += 1
                if consecutive_skips >= cfg.max_consecutive_skips:
                    culprit = first_nonfinite_grad(ddp_model)
                    raise MochaTrainingError(
                        f"step {step + 1}: {consecutive_skips} consecutive steps skipped for non-finite "
                        f"gradients (loss {mean_loss}; first non-finite gradient: "
                        f"{culprit or 'none, the loss itself'}); stopping (max_consecutive_skips)")
            # The GradScaler's unscale_ saw these same gradients: after a non-finite step it lowers its
            # scale, as when its own step skips.
            scaler.update()
            lr = sched.get_last_lr()[0]
            sched.step()
            step += 1
            if device_sync is not None:
                device_sync()
            step_s = time.perf_counter() - t_step
            if ctx.is_main:
                rec = {"step": step, "loss": mean_loss, "lr": lr, "grad_norm": float(grad_norm), **scalars,
                       "skipped": not finite, "skipped_steps": skipped_steps, "step_s": round(step_s, 6),
                       "data_s": round(data_s, 6)}
                logger.record(rec)
                if step % cfg.log_every == 0 or step == cfg.steps:
                    now = time.time()
                    logger.scalars("train", {**{k: v for k, v in rec.items() if k not in ("step", "skipped")},
                                             "steps_per_s": cfg.log_every / max(now - t_last, 1e-9)}, step)
                    t_last = now
                if cfg.image_every > 0 and (step % cfg.image_every == 0 or step == 1):
                    logger.images(task.images(vis), step)
                if logger.bar is not None:
                    logger.bar.update(1)
                    logger.bar.set_postfix(loss=f"{mean_loss:.4f}", lr=f"{lr:.2e}", skipped=skipped_steps)
            if cfg.val_every > 0 and (step % cfg.val_every == 0 or step == cfg.steps):
                last_val = validate()
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                if ctx.is_main:
                    ck.save_training_checkpoint(cfg.out_dir, step, model, state_dict(last_val), cfg.keep_last)
                barrier(ctx)
            if step >= cfg.steps:
                break
            t_wait = time.perf_counter()
        epoch += 1
    logger.close()
    return {"step": step, "best": best, "last_val": last_val, "out_dir": cfg.out_dir}
