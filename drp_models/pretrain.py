"""DRP pre-training from videos (Algorithm 1 of the supplementary), as one loop.

``pretrain(cfg, logdir)`` trains a `DRPModel` on an atomic-action cache (or on raw videos, which it
extracts first), writes a run folder (config.json, metrics.jsonl, TensorBoard events, checkpoints,
losses.png) and finally the pre-trained weights in ``logdir/pretrained/`` (`save_pretrained`).

Calling it again on the same logdir resumes from the latest checkpoint: same step counter, same
optimizer state, same random streams (torch, numpy, python, the MAE masking generator and the clip
sampler), so a run killed and restarted continues as if it had not been killed.

The run's settings and the schedules of its two stages are :mod:`drp_models.pretrain_config`.

Distributed: under ``torchrun`` (WORLD_SIZE > 1) each process joins the process group (gloo on
CPU, nccl on CUDA), the model is wrapped in DistributedDataParallel, every rank samples its own clip
stream, ``batch_size`` is the global batch (split evenly over the ranks), rank 0 logs and saves.

Distributed helpers: :mod:`drp_models.runtime.distributed`. Command line:
:mod:`drp_models.pretrain_cli` (``drp pretrain ...`` or ``python -m drp_models.pretrain ...``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from drp_envs.atomic import TokenSpec
from drp_envs.output_paths import folder_problem
from drp_models.config import ModelConfig, config_to_dict
from drp_models.optim import adam
from drp_models.pretrain_config import (
    PretrainConfig,
    resume_changes,
    stages_at,
)
from drp_models.pretrain_report import model_card, plot_losses
from drp_models.pretrain_validation import validation_losses, validation_windows
from drp_models.pretrained import config_differences, save_pretrained
from drp_models.runtime.allocator import keep_freed_memory
from drp_models.runtime.checkpoint import (
    capture_rng_state,
    checkpoint_path,
    load_checkpoint,
    load_newest_good,
    prune_checkpoints,
    restore_rng_state,
    save_checkpoint,
)
from drp_models.runtime.distributed import (
    Distributed,
    barrier,
    gather,
    init_distributed,
    leave,
    mean_over_ranks,
    param_checksum,
    pick_device,
    stop_agreed,
)
from drp_models.runtime.inplace import inplace_activations
from drp_models.runtime.run_folder import CONFIG_FILE, RunLogger
from drp_models.runtime.run_lock import RunLock
from drp_models.runtime.stop_signals import stop_on_signals

CHECKPOINT_FORMAT = "drp-pretrain"


def _check_data_fits_model(atomic: Any, model_cfg: ModelConfig, where: Path) -> None:
    """Refuse an atomic-action cache whose tokens the model cannot read."""
    diffs = atomic.spec.differences(TokenSpec.from_model(model_cfg), ("cache", "model"))
    if diffs:
        raise ValueError(f"atomic-action cache {where} does not fit the model: " + "; ".join(diffs)
                         + " (extract again with matching --num-points/--patch-size/--mode)")


def _open_sampler(cfg: PretrainConfig, model_cfg: ModelConfig, logdir: Path, ctx: Distributed):
    """Line 2 of Algorithm 1: the unlabeled video dataset D, as a clip sampler over its cache
    (over the training part of the cache's ``split.json`` where it has one), and that split."""
    from drp_models.data.extract import extract_corpus
    from drp_models.data.sampler import ClipSampler
    from drp_models.data.shards import is_cache
    from drp_models.data.split import SPLIT_FILE, read_split

    data = Path(cfg.data).expanduser()  # there and readable: check_paths
    if is_cache(data):
        cache = data
    else:
        cache = extraction_folder(cfg, logdir)
        if ctx.rank == 0:  # one extraction; finished shards are never rebuilt
            extract_corpus(data, cache, config=TokenSpec.from_model(model_cfg).atomic_config(),
                           min_frames=cfg.seq_len, seed=cfg.seed, progress=cfg.progress)
        barrier(ctx)
    split = read_split(cache) if (cache / SPLIT_FILE).is_file() else None
    sampler = ClipSampler(cache, seq_len=cfg.seq_len, seed=cfg.seed, rank=ctx.rank,
                          world_size=ctx.world_size,
                          videos=split.train if split is not None else None)
    _check_data_fits_model(sampler.config, model_cfg, cache)
    return sampler, split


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


def check_paths(cfg: PretrainConfig, logdir: Path) -> None:
    """Refuse, before any work, a run folder or extraction folder that is a file (or lies under
    one), and data that is not there or is a cache that cannot be read (a ``meta.json`` of
    something else, a cache of another format, a damaged shard, tokens the model cannot read):
    a one-line error naming the path."""
    from drp_models.data.shards import SHARD_GLOB, is_cache, read_cache_config, read_shard

    problem = folder_problem(logdir)
    if problem is not None:
        raise ValueError(f"--logdir {problem}")
    if cfg.data is None:
        raise ValueError("PretrainConfig.data is required: a video corpus or an extract cache")
    data = Path(cfg.data).expanduser()
    if not data.exists():
        raise FileNotFoundError(f"pre-training data {data} does not exist")
    if is_cache(data):
        _check_data_fits_model(read_cache_config(data), cfg.model_config(), data)
        for shard in sorted(data.glob(SHARD_GLOB)):
            read_shard(shard)
        return
    problem = folder_problem(extraction_folder(cfg, logdir))
    if problem is not None:
        raise ValueError(f"the extraction folder (--cache-dir) {problem}")


def extraction_folder(cfg: PretrainConfig, logdir: Path) -> Path:
    """Where raw videos are extracted: ``cache_dir``, by default ``<logdir>-atomic``."""
    return Path(cfg.cache_dir) if cfg.cache_dir else logdir.parent / f"{logdir.name}-atomic"


def snapshot_folder(logdir: str | Path, step: int) -> Path:
    """Where a run's snapshot bundle of ``step`` is written (``snapshot_every``)."""
    return Path(logdir) / "snapshots" / f"step-{step:09d}"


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


# ----------------------------------------------------------------------------- Algorithm 1


@stop_on_signals
def pretrain(cfg: PretrainConfig, logdir: str | Path, take_over: bool = False) -> Path:
    """Run (or resume) DRP pre-training; returns the folder of the final pre-trained weights.

    The paths are checked before anything is made (:func:`check_paths`). ``logdir`` is locked
    for the run's life (`drp_models.runtime.run_lock`): a second run on it, in another process
    or in this one, is refused; ``take_over=True`` takes it from a run of this process instead.
    A resumed run says so (step, checkpoint) on stdout. Resuming with a config that differs from
    the stored run's is an error listing the differences, except for the fields of
    :data:`APPLIED_ON_RESUME`, which are applied and recorded (``resume_changes`` in
    config.json). SIGINT / SIGTERM save a checkpoint at the current step and raise
    `drp_models.runtime.stop_signals.RunInterrupted` (no final weights are written)."""
    logdir = Path(logdir)
    check_paths(cfg, logdir)
    lock = (RunLock(logdir, owner="a pre-training run", take_over=take_over)
            if int(os.environ.get("RANK", "0")) == 0 else None)
    try:
        return _pretrain(cfg, logdir)
    finally:
        if lock is not None:
            lock.release()


def _pretrain(cfg: PretrainConfig, logdir: Path) -> Path:
    """Algorithm 1 in its stages: build the run (lines 1-2), resume it, train, write the
    weights."""
    _refuse_other_runs(logdir)
    run = _PretrainRun(cfg, logdir)
    run.resume()
    run.train()
    return run.finish()


class _PretrainRun:
    """One pre-training run on one rank: the model of line 1, its optimizer, the MAE masking
    generator, the clip sampler of line 2, the step reached and the settings changed on
    resume."""

    def __init__(self, cfg: PretrainConfig, logdir: Path) -> None:
        from drp_models.model import DRPModel

        self.cfg, self.logdir = cfg, logdir
        self.ctx = ctx = init_distributed()
        self.device = device = pick_device(cfg.device, ctx)
        if cfg.performance.keep_freed_memory:
            keep_freed_memory(device)
        if cfg.batch_size % ctx.world_size:
            raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the "
                             f"{ctx.world_size} DDP processes")
        self.model_cfg = cfg.model_config()
        torch.manual_seed(cfg.seed + ctx.rank)
        np.random.seed(cfg.seed + ctx.rank)
        random.seed(cfg.seed + ctx.rank)
        # Line 1: initialize DAE (zeta), latent dynamics model (theta), image encoder, decoder.
        self.model = DRPModel(self.model_cfg).to(device)
        inplace_activations(self.model, cfg.performance.inplace_activations)
        self.optimizer = adam(self.model.parameters(), cfg.lr, cfg.adam_eps,
                              cfg.performance.fused_adam)
        self.masking = torch.Generator(device=device)  # draws the MAE masks (Eq. 5)
        self.masking.manual_seed(cfg.seed * 1000 + ctx.rank)
        # Line 2: load the unlabeled video dataset D.
        self.sampler, split = _open_sampler(cfg, self.model_cfg, logdir, ctx)
        self.validation = (validation_windows(self.sampler, split, cfg.validate_clips, cfg.seed)
                           if split is not None and cfg.validate_every else None)
        self.last_validation: dict[str, float] = {}
        self.step = 0
        self.resume_log: list[dict[str, Any]] = []

    def resume(self) -> None:
        """Continue from the newest checkpoint that loads (a damaged one is set aside by rank 0
        with a warning): weights, optimizer, step and, on as many ranks as before, the random
        streams; the settings changed on resume applied and recorded."""
        cfg, logdir, ctx = self.cfg, self.logdir, self.ctx
        found = load_newest_good(logdir, lambda path: _read_checkpoint(path, self.device),
                                 set_aside_bad=ctx.rank == 0)
        if found is None:
            return
        state = found[0]
        diffs = config_differences(state["model_config"], config_to_dict(self.model_cfg))
        if diffs:
            raise ValueError(f"{logdir} holds a run of another model ({'; '.join(diffs)}); "
                             "use a new --logdir")
        self.resume_log = list(state.get("resume_changes", []))
        changes = resume_changes(state.get("pretrain_config", {}), cfg, logdir)
        for name, (old, new) in changes.items():
            self.resume_log.append({"step": int(state["step"]), "field": name, "from": old,
                                    "to": new})
        if ctx.rank == 0:  # as drp finetune says it
            print(f"resuming {logdir} at step {int(state['step'])} (checkpoint {found[1]})",
                  flush=True)
            for name, (old, new) in changes.items():
                print(f"applied on resume: {name} {old!r} -> {new!r}", flush=True)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        if state["world_size"] == ctx.world_size:
            mine = state["ranks"][ctx.rank]
            restore_rng_state(mine["rng"])
            self.masking.set_state(mine["masking"].cpu())
            self.sampler.load_state_dict(mine["sampler"]["state_dict"])
        elif ctx.rank == 0:
            print(f"resuming a {state['world_size']}-process run on {ctx.world_size}: weights, "
                  "optimizer and step restored, random streams re-seeded", file=sys.stderr)

    def save(self, at: int) -> None:
        """A checkpoint at step ``at`` (every rank's random streams, gathered to rank 0)."""
        ctx, model = self.ctx, self.model
        ranks = gather({"rng": capture_rng_state(), "masking": self.masking.get_state(),
                        "sampler": {"state_dict": self.sampler.state_dict()},
                        "param_checksum": param_checksum(model)}, ctx)
        if len({r["param_checksum"] for r in ranks}) > 1:
            raise RuntimeError(f"DDP ranks hold different parameters at step {at}")
        if ctx.rank == 0:
            save_checkpoint(checkpoint_path(self.logdir, at), {
                "format": CHECKPOINT_FORMAT,
                "step": at, "model": model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "model_config": config_to_dict(self.model_cfg),
                "pretrain_config": self.cfg.to_dict(), "world_size": ctx.world_size,
                "ranks": ranks, "resume_changes": self.resume_log,
            })
            prune_checkpoints(self.logdir, keep=self.cfg.keep_checkpoints)

    def train(self) -> None:
        """Lines 3-13 until ``cfg.steps`` or a stop signal, logging and saving as configured."""
        cfg, ctx, device, model = self.cfg, self.ctx, self.device, self.model
        losses: torch.nn.Module = _Losses(model)
        if ctx.enabled:
            losses = DistributedDataParallel(
                losses, device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=True,  # each stage of the schedule trains part of it
            )
        self.logger = RunLogger(self.logdir, config={
            **cfg.to_dict(), "torch_threads": torch.get_num_threads(),
            "resume_changes": self.resume_log}, resume_step=self.step, rank=ctx.rank)
        amp = cfg.autocast(device)
        local_batch = cfg.batch_size // ctx.world_size
        bar = tqdm(total=cfg.steps, initial=self.step, desc="pretrain", unit="step",
                   disable=not cfg.progress or ctx.rank != 0)
        sums: dict[str, list[float]] = {}  # metric -> [sum, count] since the last log entry
        count, tick = 0, time.perf_counter()
        model.train()
        if self.step == 0:
            self.validate()  # the start of the validation curves
        while self.step < cfg.steps and not stop_agreed(ctx, device):  # Line 3: every iteration
            # Line 4: randomly sample videos o_{1:T} ~ D (pixels + their atomic actions).
            batch = _to_device(self.sampler.sample(local_batch), device)
            # Lines 5-8 (flow, foreground mask M_1, K tracked keypoints, patches u_t^k) are not
            # redone here: `drp extract` precomputed them once per video; the batch carries
            # u_t^k as atomic_flow / atomic_coords / atomic_mask.
            stages = stages_at(cfg, self.model_cfg, self.step)
            with amp:
                # Lines 9-10: tokenize u_t^k, prepend [MAT], encode with the DAE (+ L_MAE,
                # Eq. 5). Line 11: a^agg_t from the updated [MAT]. Line 12: z_t ~ q(z_t |
                # z_{t-1}, a^agg_{t-1}, o_t). Line 13: L_dyn of Eq. 6. (All inside
                # DRPModel.losses, per `stages`.)
                loss, metrics = losses(batch, self.masking, stages, cfg.decode_fraction)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            self.optimizer.step()
            self.step += 1
            step = self.step
            for k, v in {**metrics, "grad_norm": grad_norm}.items():
                total = sums.setdefault(k, [0.0, 0])
                total[0], total[1] = total[0] + float(v), total[1] + 1
            count += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                now = time.perf_counter()
                means = mean_over_ranks({k: v / n for k, (v, n) in sums.items()}, ctx, device)
                means["clips_per_s"] = count * cfg.batch_size / max(now - tick, 1e-9)
                means["stage_recompose"] = float("recompose" in stages)
                self.logger.log(step, {f"pretrain/{k}": v for k, v in means.items()})
                bar.set_postfix(loss=f"{means['loss']:.3f}", refresh=False)
                sums, count, tick = {}, 0, now
            if cfg.validate_every and (step % cfg.validate_every == 0 or step == cfg.steps):
                self.validate()
            if step % cfg.save_every == 0 or step == cfg.steps:
                self.save(step)
            if cfg.snapshot_every and step % cfg.snapshot_every == 0 and step < cfg.steps \
                    and ctx.rank == 0:
                self.write_weights(snapshot_folder(self.logdir, step),
                                   f"a snapshot (every {cfg.snapshot_every} steps)")
            bar.update(1)
        bar.close()

    def validate(self) -> None:
        """Both losses on the fixed held-out windows (rank 0; drp_models.pretrain_validation),
        logged at the current step as ``validation/<part>/<metric>``."""
        if self.validation is None or self.validation.empty or self.ctx.rank != 0:
            return
        cfg = self.cfg
        self.last_validation = validation_losses(
            self.model, self.sampler, self.validation, cfg.batch_size, cfg.seed, self.device,
            lambda: cfg.autocast(self.device))
        self.logger.log(self.step, self.last_validation)

    def write_weights(self, out: Path, why: str) -> None:
        """The model at the current step as a bundle in ``out`` (rank 0): its weights, the
        record of the run (atomic config, steps, config, the step it was taken at and
        ``why``, the last validation pass) and its model card."""
        cfg, step = self.cfg, self.step
        atomic = dataclasses.asdict(self.sampler.config)
        taken = {"step": step, "why": why, "validation": self.last_validation}
        save_pretrained(self.model, out, extra={"atomic": atomic, "steps": step,
                                                "pretrain": cfg.to_dict(), "taken_at": taken},
                        model_card=model_card(cfg, step, atomic, self.last_validation, why))

    def finish(self) -> Path:
        """The pre-trained weights in ``logdir/pretrained`` (with their model card and the loss
        plot), once every step is made; a run stopped by a signal keeps its step in a
        checkpoint and writes no weights."""
        cfg, ctx, step = self.cfg, self.ctx, self.step
        out = self.logdir / "pretrained"
        if step < cfg.steps:  # stopped by a signal: keep the step reached, not final weights
            if step % cfg.save_every:  # the same on every rank: save() gathers from all
                self.save(step)
            self.logger.close()
            leave(ctx)
            return out
        if ctx.rank == 0:
            self.write_weights(out, "the last step of the run (steps)")
            plot_losses(self.logdir)
        self.logger.close()
        barrier(ctx)
        leave(ctx)
        return out


if __name__ == "__main__":  # python -m drp_models.pretrain: the arguments of drp pretrain
    from drp_models.pretrain_cli import main

    sys.exit(main())
