"""DRP pre-training from videos (Algorithm 1 of the supplementary), as one loop.

``pretrain(cfg, logdir)`` trains a `DRPModel` on an atomic-action cache (or on raw videos, which it
extracts first), writes a run folder (config.json, metrics.jsonl, TensorBoard events, checkpoints,
losses.png) and finally the pre-trained weights in ``logdir/pretrained/`` (`save_pretrained`).

Calling it again on the same logdir resumes from the latest checkpoint: same step counter, same
optimizer state, same random streams (torch, numpy, python, the MAE masking generator and the clip
sampler), so a run killed and restarted continues as if it had not been killed.

Schedules:
- ``"sequential"`` (the main paper): Deconstruct first (L_MAE, Eq. 5, only) for
  ``deconstruct_fraction`` of the steps, then Recompose (L_dyn, Eq. 6).
- ``"joint"``: L = mae_weight * L_MAE + L_dyn at every step.
An action-free model (``action_source="none"``, the IPV baseline) has no a^agg to learn: it trains
L_dyn only, whatever the schedule.

Distributed: under ``torchrun`` (WORLD_SIZE > 1) each process joins the process group (gloo on
CPU, nccl on CUDA), the model is wrapped in DistributedDataParallel, every rank samples its own clip
stream, ``batch_size`` is the global batch (split evenly over the ranks), rank 0 logs and saves.

Command line: ``drp pretrain --preset small --data PATH --steps N --logdir DIR`` or
``python -m drp_models.pretrain ...`` (same arguments).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import random
import sys
import time
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from drp_models.config import ModelConfig, config_from_dict, config_to_dict, get_preset
from drp_models.optim import adam
from drp_models.pretrained import config_differences, save_pretrained
from drp_models.runtime.checkpoint import (
    capture_rng_state,
    checkpoint_path,
    load_checkpoint,
    load_newest_good,
    prune_checkpoints,
    restore_rng_state,
    save_checkpoint,
)
from drp_models.runtime.command_errors import report, report_interrupt, user_error_message
from drp_models.runtime.device import autocast, default_device, parse_device
from drp_models.runtime.run_folder import CONFIG_FILE, RunLogger, read_metrics
from drp_models.runtime.run_lock import RunLock
from drp_models.runtime.stop_signals import stop_on_signals, stop_requested

CHECKPOINT_FORMAT = "drp-pretrain"
# PretrainConfig fields a resumed run takes from the new arguments (how long it runs, how often it
# logs and saves, where it runs); any other difference from the stored run is an error.
APPLIED_ON_RESUME = ("steps", "log_every", "save_every", "keep_checkpoints", "progress",
                     "device", "amp")
# "sequential": Deconstruct (L_MAE) then Recompose (L_dyn), as the paper; "joint": both at once;
# "deconstruct": L_MAE only -- a DAE without dynamics pre-training (the "DRP w/o dyn." ablation),
# its latent dynamics model left at initialisation.
SCHEDULES = ("sequential", "joint", "deconstruct")
DECONSTRUCT = ("deconstruct",)
RECOMPOSE = ("recompose",)
JOINT = ("deconstruct", "recompose")

# Ablations of the paper, as switches of the model config (Sections 11.1 and main paper).
ABLATIONS: dict[str, tuple[str, str, Any]] = {
    "no-coord-emb": ("dae", "use_coord_emb", False),  # DRP w/o Coord. Emb.
    "no-temp-emb": ("dae", "use_temp_emb", False),  # DRP w/o Temp. Emb.
    "no-intra": ("dae", "use_intra", False),  # w/o Intra-Atten
    "no-inter": ("dae", "use_inter", False),  # w/o Inter-Atten
    "global-flow": ("dae", "global_flow", True),  # Global Flow: one whole-field token per frame
    "action-free": ("", "action_source", "none"),  # APV / IPV: action-free latent model
    "context": ("", "context", True),  # IPV: its decoder reads a context frame (with action-free)
}


@dataclass
class PretrainConfig:
    """Everything one pre-training run needs; Table 5 values are the defaults."""

    preset: str = "small"  # model preset ("small" | "paper"), used when model is None
    model: ModelConfig | None = None  # explicit model config (overrides preset)
    data: str | None = None  # raw video corpus or an atomic-action cache folder (drp extract)
    cache_dir: str | None = None  # where raw videos are extracted (default: <logdir>-atomic)
    seq_len: int = 25  # video segment length T (Table 5)
    batch_size: int = 16  # clips per update, global over all DDP ranks (Table 5)
    lr: float = 3e-4  # Adam learning rate (Table 5)
    adam_eps: float = 1e-5  # Adam epsilon (IPV / DreamerV2)
    grad_clip: float = 100.0  # global gradient-norm clip (IPV / DreamerV2)
    steps: int = 600_000  # training iterations (Table 5: 6e5)
    schedule: str = "sequential"  # one of SCHEDULES (above)
    deconstruct_fraction: float = 0.5  # sequential: share of the steps spent on L_MAE only
    log_every: int = 100  # steps between metrics.jsonl / TensorBoard entries (means over them)
    save_every: int = 5000  # steps between checkpoints
    keep_checkpoints: int = 2  # newest checkpoints kept on disk
    seed: int = 0
    amp: bool = True  # bf16 autocast on CUDA (never on CPU)
    device: str | None = None  # default: cuda if available, else cpu
    # fraction of each clip's frames whose image term of L_dyn (Eq. 6) is decoded: 1.0 is the
    # paper's loss, below 1 an unbiased estimate at that fraction of the decoder's cost
    decode_fraction: float = 1.0
    fused_adam: bool = True  # PyTorch's fused Adam kernel where available (same update rule)
    progress: bool = True  # tqdm progress bar (rank 0)

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not 0.0 <= self.deconstruct_fraction <= 1.0:
            raise ValueError(
                f"deconstruct_fraction must be in [0, 1], got {self.deconstruct_fraction}"
            )
        for name in ("seq_len", "batch_size", "steps", "log_every", "save_every",
                     "keep_checkpoints"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"PretrainConfig.{name} must be an int >= 1, got {value!r}")
        if not 0.0 < self.decode_fraction <= 1.0:
            raise ValueError(f"PretrainConfig.decode_fraction must be in (0, 1], got "
                             f"{self.decode_fraction}")
        if self.lr <= 0 or self.adam_eps <= 0 or self.grad_clip <= 0:
            raise ValueError("PretrainConfig.lr, adam_eps and grad_clip must be > 0")

    def model_config(self) -> ModelConfig:
        """The model config of the run: ``model`` if given, else the preset's."""
        return self.model if self.model is not None else get_preset(self.preset)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the model config resolved), as written to the run's config.json."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "model"}
        d["model"] = config_to_dict(self.model_config())
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PretrainConfig:
        """Inverse of `to_dict`."""
        d = dict(d)
        model = d.pop("model", None)
        return cls(**d, model=config_from_dict(model) if model is not None else None)


def apply_ablation(cfg: ModelConfig, name: str) -> ModelConfig:
    """A copy of ``cfg`` with one of `ABLATIONS` switched on."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; known: {', '.join(ABLATIONS)}")
    part, key, value = ABLATIONS[name]
    if part:
        sub = dataclasses.replace(getattr(cfg, part), **{key: value})
        return dataclasses.replace(cfg, **{part: sub})
    return dataclasses.replace(cfg, **{key: value})


def stages_at(cfg: PretrainConfig, model_cfg: ModelConfig, step: int) -> tuple[str, ...]:
    """Which losses the update at ``step`` (0-based) optimizes under the run's schedule."""
    if model_cfg.action_source == "none":
        return RECOMPOSE  # the action-free baseline has no DAE to deconstruct with
    if cfg.schedule == "joint":
        return JOINT
    if cfg.schedule == "deconstruct":
        return DECONSTRUCT
    return DECONSTRUCT if step < round(cfg.deconstruct_fraction * cfg.steps) else RECOMPOSE


# ----------------------------------------------------------------------------- pieces of the run


@dataclass
class _Dist:
    """Where this process stands in a (possibly single-process) distributed run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False  # this call initialised the process group (and tears it down)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def _init_distributed() -> _Dist:
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return _Dist()
    owns = False
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
        owns = True
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
    return _Dist(dist.get_rank(), dist.get_world_size(), local_rank, owns)


def _pick_device(cfg: PretrainConfig, ctx: _Dist) -> torch.device:
    if cfg.device is not None:
        device = torch.device(cfg.device)
    else:
        device = default_device()
    if device.type == "cuda" and ctx.enabled:
        device = torch.device("cuda", ctx.local_rank)
    return device


def _check_data_fits_model(atomic: Any, model_cfg: ModelConfig, where: Path) -> None:
    """Refuse an atomic-action cache whose tokens the model cannot read."""
    from drp_envs.atomic import TokenSpec

    diffs = atomic.spec.differences(TokenSpec.from_model(model_cfg), ("cache", "model"))
    if diffs:
        raise ValueError(f"atomic-action cache {where} does not fit the model: " + "; ".join(diffs)
                         + " (extract again with matching --num-points/--patch-size/--mode)")


def _open_sampler(cfg: PretrainConfig, model_cfg: ModelConfig, logdir: Path, ctx: _Dist):
    """Line 2 of Algorithm 1: the unlabeled video dataset D, as a clip sampler over its cache."""
    from drp_envs.atomic import TokenSpec
    from drp_models.data.extract import extract_corpus
    from drp_models.data.sampler import ClipSampler
    from drp_models.data.shards import is_cache

    if cfg.data is None:
        raise ValueError("PretrainConfig.data is required: a video corpus or an extract cache")
    data = Path(cfg.data).expanduser()
    if not data.exists():
        raise FileNotFoundError(f"pre-training data {data} does not exist")
    if is_cache(data):
        cache = data
    else:
        cache = Path(cfg.cache_dir) if cfg.cache_dir else logdir.parent / f"{logdir.name}-atomic"
        if ctx.rank == 0:  # one extraction; finished shards are never rebuilt
            extract_corpus(data, cache, config=TokenSpec.from_model(model_cfg).atomic_config(),
                           min_frames=cfg.seq_len, seed=cfg.seed, progress=cfg.progress)
        if ctx.enabled:
            dist.barrier()
    sampler = ClipSampler(cache, seq_len=cfg.seq_len, seed=cfg.seed, rank=ctx.rank,
                          world_size=ctx.world_size)
    _check_data_fits_model(sampler.config, model_cfg, cache)
    return sampler


def _sampler_rng(sampler: Any) -> np.random.Generator | None:
    rng = getattr(sampler, "rng", None) or getattr(sampler, "_rng", None)
    return rng if isinstance(rng, np.random.Generator) else None


def _sampler_state(sampler: Any) -> Any:
    """The clip sampler's random state (its own ``state_dict`` when it has one)."""
    if hasattr(sampler, "state_dict"):
        return {"state_dict": sampler.state_dict()}
    rng = _sampler_rng(sampler)
    return None if rng is None else {"bit_generator": rng.bit_generator.state}


def _load_sampler_state(sampler: Any, state: Any) -> None:
    if state is None:
        return
    if "state_dict" in state:
        sampler.load_state_dict(state["state_dict"])
    elif (rng := _sampler_rng(sampler)) is not None:
        rng.bit_generator.state = state["bit_generator"]


class _Losses(torch.nn.Module):
    """Routes `DRPModel.losses` through ``forward`` so that DistributedDataParallel sees it."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: dict, generator: torch.Generator, stages: tuple[str, ...],
                decode_fraction: float = 1.0):
        return self.model.losses(batch, generator=generator, stages=stages,
                                 decode_fraction=decode_fraction)


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v
            for k, v in batch.items()}


def _mean_over_ranks(values: dict[str, float], ctx: _Dist, device: torch.device) -> dict:
    if not ctx.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return dict(zip(keys, (t / ctx.world_size).tolist(), strict=True))


def _gather(obj: Any, ctx: _Dist) -> list[Any]:
    if not ctx.enabled:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def _checksum(model: torch.nn.Module) -> float:
    """Sum of all parameters (float64): equal on every DDP rank while they stay in sync."""
    with torch.no_grad():
        return float(sum(p.double().sum() for p in model.parameters()))


def plot_losses(logdir: str | Path, out: str | Path | None = None) -> Path | None:
    """Plot every logged metric whose name contains "loss" to ``logdir/losses.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = read_metrics(logdir)
    first = ("pretrain/mae_loss", "pretrain/dyn_loss")  # L_MAE (Eq. 5), L_dyn (Eq. 6) on top
    names = sorted({k for e in entries for k in e if "loss" in k},
                   key=lambda k: (first.index(k) if k in first else len(first), k))
    out = Path(out) if out is not None else Path(logdir) / "losses.png"
    fig, axes = plt.subplots(len(names) or 1, 1, figsize=(7, 2.4 * max(len(names), 1)),
                             squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=False):
        points = [(e["step"], e[name]) for e in entries if e.get(name) is not None]
        if points:
            ax.plot(*zip(*points, strict=True), lw=1.2)
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(f"DRP pre-training: {Path(logdir).name}", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _model_card(cfg: PretrainConfig, step: int, atomic: Any) -> str:
    return (
        "# DRP pre-trained model\n\n"
        "Dual-Attention Encoder (+ MAE decoder) and latent dynamics model (RSSM, conv image\n"
        "encoder/decoder), pre-trained by Algorithm 1 of DRP (CVPR 2026).\n\n"
        f"- preset: {cfg.preset} (model config: config.json)\n"
        f"- data: {cfg.data}\n"
        f"- steps: {step} (schedule {cfg.schedule}), batch {cfg.batch_size} x T={cfg.seq_len}\n"
        f"- atomic actions: {atomic}\n\n"
        "Load with `drp_models.load_pretrained(<this folder>)`.\n"
    )


def _refuse_other_runs(logdir: Path) -> None:
    """A fine-tuning run folder is not a pre-training one: refuse it before writing anything."""
    config = logdir / CONFIG_FILE
    try:
        stored = json.loads(config.read_text()) if config.is_file() else {}
    except (OSError, json.JSONDecodeError):
        stored = {}
    if isinstance(stored, dict) and "finetune" in stored:
        raise ValueError(f"{logdir} is a fine-tuning run folder (drp finetune), not a "
                         "pre-training one: use another --logdir")


def _read_checkpoint(path: Path, device: torch.device) -> dict:
    state = load_checkpoint(path, map_location=device)
    if state.get("format", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT or "model" not in state:
        raise ValueError(f"{path} is not a pre-training checkpoint (format "
                         f"{state.get('format')!r}): use another --logdir")
    return state


def resume_changes(stored: dict[str, Any], cfg: PretrainConfig, logdir: Path
                   ) -> dict[str, tuple[Any, Any]]:
    """``{field: (stored, given)}`` of the :data:`APPLIED_ON_RESUME` fields that ``cfg`` changes
    in the stored run's config; any other difference raises ValueError listing them all."""
    given = cfg.to_dict()
    applied, problems = {}, []
    for name in sorted(set(given) - {"model"}):
        old, new = stored.get(name), given[name]
        if old == new:
            continue
        if name in APPLIED_ON_RESUME:
            applied[name] = (old, new)
        else:
            problems.append(f"{name}: run {old!r}, given {new!r}")
    if problems:
        raise ValueError(f"{logdir} holds a run that these arguments contradict "
                         f"({'; '.join(problems)}): pass the run's values (its config.json) or "
                         "use a new --logdir")
    return applied


def _stop_agreed(ctx: _Dist, device: torch.device) -> bool:
    """Whether a SIGINT / SIGTERM came (to any rank: all of them stop at the same step)."""
    asked = stop_requested() is not None
    if not ctx.enabled:
        return asked
    flag = torch.tensor([float(asked)], device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item() > 0)


# ----------------------------------------------------------------------------- Algorithm 1


@stop_on_signals
def pretrain(cfg: PretrainConfig, logdir: str | Path) -> Path:
    """Run (or resume) DRP pre-training; returns the folder of the final pre-trained weights.

    ``logdir`` is locked for the run's life (`drp_models.runtime.run_lock`). Resuming with a
    config that differs from the stored run's is an error listing the differences, except for
    the fields of :data:`APPLIED_ON_RESUME`, which are applied and recorded
    (``resume_changes`` in config.json). SIGINT / SIGTERM save a checkpoint at the current
    step and raise `drp_models.runtime.stop_signals.RunInterrupted` (no final weights are
    written)."""
    logdir = Path(logdir)
    lock = RunLock(logdir) if int(os.environ.get("RANK", "0")) == 0 else None
    try:
        return _pretrain(cfg, logdir)
    finally:
        if lock is not None:
            lock.release()


def _pretrain(cfg: PretrainConfig, logdir: Path) -> Path:
    from drp_models.model import DRPModel

    _refuse_other_runs(logdir)
    ctx = _init_distributed()
    device = _pick_device(cfg, ctx)
    if cfg.batch_size % ctx.world_size:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the "
                         f"{ctx.world_size} DDP processes")
    model_cfg = cfg.model_config()
    torch.manual_seed(cfg.seed + ctx.rank)
    np.random.seed(cfg.seed + ctx.rank)
    random.seed(cfg.seed + ctx.rank)

    # Line 1: initialize DAE (zeta), latent dynamics model (theta), image encoder and decoder.
    model = DRPModel(model_cfg).to(device)
    optimizer = adam(model.parameters(), cfg.lr, cfg.adam_eps, cfg.fused_adam)
    masking = torch.Generator(device=device)  # draws the MAE masks (Eq. 5)
    masking.manual_seed(cfg.seed * 1000 + ctx.rank)
    # Line 2: load the unlabeled video dataset D.
    sampler = _open_sampler(cfg, model_cfg, logdir, ctx)

    step = 0
    resume_log: list[dict[str, Any]] = []
    # the newest checkpoint that loads; a damaged one is set aside (by rank 0) with a warning
    found = load_newest_good(logdir, lambda path: _read_checkpoint(path, device),
                             set_aside_bad=ctx.rank == 0)
    if found is not None:
        state = found[0]
        diffs = config_differences(state["model_config"], config_to_dict(model_cfg))
        if diffs:
            raise ValueError(f"{logdir} holds a run of another model ({'; '.join(diffs)}); "
                             "use a new --logdir")
        resume_log = list(state.get("resume_changes", []))
        for name, (old, new) in resume_changes(state.get("pretrain_config", {}), cfg,
                                               logdir).items():
            resume_log.append({"step": int(state["step"]), "field": name, "from": old,
                               "to": new})
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step = int(state["step"])
        if state["world_size"] == ctx.world_size:
            mine = state["ranks"][ctx.rank]
            restore_rng_state(mine["rng"])
            masking.set_state(mine["masking"].cpu())
            _load_sampler_state(sampler, mine["sampler"])
        elif ctx.rank == 0:
            print(f"resuming a {state['world_size']}-process run on {ctx.world_size}: weights, "
                  "optimizer and step restored, random streams re-seeded", file=sys.stderr)
    losses = _Losses(model)
    if ctx.enabled:
        losses = DistributedDataParallel(
            losses, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True,  # each stage of the schedule trains part of the model
        )
    logger = RunLogger(logdir, config={**cfg.to_dict(), "torch_threads": torch.get_num_threads(),
                                       "resume_changes": resume_log},
                       resume_step=step, rank=ctx.rank)
    amp = autocast(device) if cfg.amp else contextlib.nullcontext()
    local_batch = cfg.batch_size // ctx.world_size
    bar = tqdm(total=cfg.steps, initial=step, desc="pretrain", unit="step",
               disable=not cfg.progress or ctx.rank != 0)
    sums: dict[str, list[float]] = {}  # metric -> [sum, count] since the last log entry
    count, tick = 0, time.perf_counter()

    def save(at: int) -> None:
        ranks = _gather({"rng": capture_rng_state(), "masking": masking.get_state(),
                         "sampler": _sampler_state(sampler),
                         "param_checksum": _checksum(model)}, ctx)
        if len({r["param_checksum"] for r in ranks}) > 1:
            raise RuntimeError(f"DDP ranks hold different parameters at step {at}")
        if ctx.rank == 0:
            save_checkpoint(checkpoint_path(logdir, at), {
                "format": CHECKPOINT_FORMAT,
                "step": at, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "model_config": config_to_dict(model_cfg), "pretrain_config": cfg.to_dict(),
                "world_size": ctx.world_size, "ranks": ranks, "resume_changes": resume_log,
            })
            prune_checkpoints(logdir, keep=cfg.keep_checkpoints)

    model.train()
    while step < cfg.steps and not _stop_agreed(ctx, device):  # Line 3: for every iteration
        # Line 4: randomly sample videos o_{1:T} ~ D (pixels + their atomic actions).
        batch = _to_device(sampler.sample(local_batch), device)
        # Lines 5-8 (flow, foreground mask M_1, K tracked keypoints, patches u_t^k) are not redone
        # here: `drp extract` precomputed them once per video; the batch carries u_t^k as
        # atomic_flow / atomic_coords / atomic_mask.
        stages = stages_at(cfg, model_cfg, step)
        with amp:
            # Lines 9-10: tokenize u_t^k, prepend [MAT], encode with the DAE (+ L_MAE, Eq. 5).
            # Line 11: a^agg_t from the updated [MAT]. Line 12: z_t ~ q(z_t | z_{t-1}, a^agg_{t-1},
            # o_t). Line 13: L_dyn of Eq. 6. (All inside DRPModel.losses, per `stages`.)
            loss, metrics = losses(batch, masking, stages, cfg.decode_fraction)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1

        for k, v in {**metrics, "grad_norm": grad_norm}.items():
            total = sums.setdefault(k, [0.0, 0])
            total[0], total[1] = total[0] + float(v), total[1] + 1
        count += 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            now = time.perf_counter()
            means = _mean_over_ranks({k: v / n for k, (v, n) in sums.items()}, ctx, device)
            means["clips_per_s"] = count * cfg.batch_size / max(now - tick, 1e-9)
            means["stage_recompose"] = float("recompose" in stages)
            logger.log(step, {f"pretrain/{k}": v for k, v in means.items()})
            bar.set_postfix(loss=f"{means['loss']:.3f}", refresh=False)
            sums, count, tick = {}, 0, now
        if step % cfg.save_every == 0 or step == cfg.steps:
            save(step)
        bar.update(1)
    bar.close()

    out = logdir / "pretrained"
    if step < cfg.steps:  # stopped by a signal: keep the step reached, not final weights
        if step % cfg.save_every:  # the same on every rank: save() gathers from all of them
            save(step)
        logger.close()
        if ctx.owns_group:
            dist.destroy_process_group()
        return out
    if ctx.rank == 0:
        atomic = dataclasses.asdict(sampler.config)
        save_pretrained(model, out, extra={"atomic": atomic, "steps": step,
                                           "pretrain": cfg.to_dict()},
                        model_card=_model_card(cfg, step, atomic))
        plot_losses(logdir)
    logger.close()
    if ctx.enabled:
        dist.barrier()
        if ctx.owns_group:
            dist.destroy_process_group()
    return out


# ----------------------------------------------------------------------------- command line


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _typed_value(key: str, text: str, kind: Any) -> Any:
    """``text`` parsed as JSON and checked against the field's type (int, float, bool, str)."""
    value = _parse_value(text)
    kinds = typing.get_args(kind) if isinstance(kind, types.UnionType) else (kind,)
    if value is None and type(None) in kinds:
        return None
    if bool in kinds and isinstance(value, bool):
        return value
    if int in kinds and isinstance(value, int) and not isinstance(value, bool):
        return value
    if float in kinds and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if str in kinds and isinstance(value, str):
        return value
    names = " or ".join(getattr(k, "__name__", str(k)) for k in kinds)
    raise ValueError(f"--set {key}={text}: expected {names}, got {type(value).__name__} "
                     f"{value!r}")


def apply_overrides(cfg: ModelConfig, assignments: Sequence[str]) -> ModelConfig:
    """Apply ``section.field=value`` (or ``field=value``) assignments to a model config; a value
    of the wrong type (``rssm.deter=1.5``) or an unknown section or field is a ValueError."""
    for item in assignments:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects key=value, got {item!r}")
        part, _, name = key.rpartition(".")
        if part not in ("", "dae", "rssm", "image"):
            raise ValueError(f"--set {key}: the section must be dae, rssm or image")
        target = getattr(cfg, part) if part else cfg
        hints = typing.get_type_hints(type(target))
        fields = {f.name for f in dataclasses.fields(target)
                  if not dataclasses.is_dataclass(hints.get(f.name))}
        if name not in fields:
            raise ValueError(f"--set {key}: unknown field; {part or 'model'} fields: "
                             f"{', '.join(sorted(fields))}")
        new = dataclasses.replace(target, **{name: _typed_value(key, text, hints[name])})
        cfg = dataclasses.replace(cfg, **{part: new}) if part else new
    return cfg


def config_from_args(args: argparse.Namespace) -> PretrainConfig:
    """The PretrainConfig an argparse namespace of `add_command`'s parser describes."""
    model = get_preset(args.preset)
    for name in args.ablation or []:
        model = apply_ablation(model, name)
    model = apply_overrides(model, args.set or [])
    defaults = PretrainConfig()
    return PretrainConfig(
        preset=args.preset, model=model, data=args.data, cache_dir=args.cache_dir,
        seq_len=args.seq_len, batch_size=args.batch_size, lr=args.lr, steps=args.steps,
        schedule=args.schedule, deconstruct_fraction=args.deconstruct_fraction,
        log_every=args.log_every, save_every=args.save_every, seed=args.seed,
        amp=not args.no_amp, device=args.device, progress=not args.quiet,
        adam_eps=defaults.adam_eps, grad_clip=defaults.grad_clip,
        decode_fraction=args.decode_fraction,
    )


def _run(args: argparse.Namespace) -> int:
    """``drp pretrain``: bad input (config, data, logdir, device), a run folder in use, an
    unreadable checkpoint, a full disk are one line on stderr and exit code 2; SIGINT / SIGTERM
    save a checkpoint and exit with 128 + the signal number."""
    try:
        parse_device(args.device)
        out = pretrain(config_from_args(args), args.logdir)
    except (ValueError, FileNotFoundError) as err:
        return report("pretrain", str(err))
    except KeyboardInterrupt as err:
        return report_interrupt("pretrain", err, f" (run folder {args.logdir})")
    except Exception as err:
        message = user_error_message(err)
        if message is None:
            raise
        return report("pretrain", message)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"pre-trained weights: {out}")
    return 0


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    d = PretrainConfig()
    parser.add_argument("--preset", default=d.preset, choices=("small", "paper"))
    parser.add_argument("--data", required=True,
                        help="video corpus (extracted first, into --cache-dir) or extract cache")
    parser.add_argument("--logdir", required=True, help="run folder (re-use it to resume)")
    parser.add_argument("--steps", type=int, default=d.steps, help="training iterations")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch")
    parser.add_argument("--seq-len", type=int, default=d.seq_len, help="clip length T")
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--schedule", default=d.schedule, choices=SCHEDULES)
    parser.add_argument("--deconstruct-fraction", type=float, default=d.deconstruct_fraction)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--ablation", action="append", choices=sorted(ABLATIONS),
                        help="paper ablation (repeatable)")
    parser.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                        help="override a model config field, e.g. dae.dim=32 (repeatable)")
    parser.add_argument("--cache-dir", default=None, help="atomic-action cache for raw videos")
    parser.add_argument("--log-every", type=int, default=d.log_every)
    parser.add_argument("--save-every", type=int, default=d.save_every)
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    parser.add_argument("--decode-fraction", type=float, default=d.decode_fraction,
                        help="fraction of each clip's frames decoded for L_dyn's image term")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``drp pretrain`` on an argparse subparsers object."""
    parser = subparsers.add_parser(
        "pretrain", help="pre-train the DAE and latent dynamics model on videos (Algorithm 1)",
        description=__doc__.split("\n\n")[0],
    )
    _add_arguments(parser)
    parser.set_defaults(func=_run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drp_models.pretrain``: the same arguments as ``drp pretrain``."""
    parser = argparse.ArgumentParser(prog="python -m drp_models.pretrain",
                                     description=__doc__.split("\n\n")[0])
    _add_arguments(parser)
    return _run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
