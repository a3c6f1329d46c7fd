"""The settings of one pre-training run (Algorithm 1): :class:`PretrainConfig`, the schedules of
its two stages, and what a resumed run may change.

Schedules:
- ``"sequential"`` (the main paper): Deconstruct first (L_MAE, Eq. 5, only) for
  ``deconstruct_fraction`` of the steps, then Recompose (L_dyn, Eq. 6).
- ``"joint"``: L = mae_weight * L_MAE + L_dyn at every step.
- ``"deconstruct"``: L_MAE only -- a DAE without dynamics pre-training (the "DRP w/o dyn."
  ablation), its latent dynamics model left at initialisation.
An action-free model (``action_source="none"``, the IPV baseline) has no a^agg to learn: it trains
L_dyn only, whatever the schedule.
"""

from __future__ import annotations

import dataclasses
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import torch

from drp_envs.config_fields import (
    NonNegativeInt,
    OneOf,
    PositiveFloat,
    PositiveInt,
    PositiveUnitFloat,
    Text,
    UnitFloat,
    check_fields,
)
from drp_models.config import (
    ModelConfig,
    config_from_dict,
    config_to_dict,
    get_preset,
    preset_names,
)
from drp_models.runtime.device import autocast

# PretrainConfig fields a resumed run takes from the new arguments (how long it runs, how often it
# logs and saves, where it runs); any other difference from the stored run is an error.
APPLIED_ON_RESUME = ("steps", "log_every", "save_every", "keep_checkpoints", "progress",
                     "device", "amp", "cpu_bf16", "keep_freed_memory", "inplace_activations")
SCHEDULES = ("sequential", "joint", "deconstruct")
# decode_fraction when none is given: the small preset decodes a quarter of each clip's frames
# for L_dyn's image term, as its fine-tuning does (docs/speed.md has the learning check); the
# paper preset every frame.
PRESET_DECODE_FRACTION = {"small": 0.25, "paper": 1.0}
DECONSTRUCT = ("deconstruct",)
RECOMPOSE = ("recompose",)
JOINT = ("deconstruct", "recompose")


@dataclass
class PretrainConfig:
    """Everything one pre-training run needs; Table 5 values are the defaults.

    ``drp pretrain`` has an option for each field but ``model`` (``--seq-len``, ``--amp`` /
    ``--no-amp``, ...), with these texts as its help (drp_models.overrides.add_field_options);
    the model config comes from ``--preset``, ``--ablation`` and ``--set section.field=value``.

    Attributes:
        preset: model preset ("small" or "paper"), used when ``model`` is None.
        model: an explicit model config (overrides ``preset``).
        data: a raw video corpus, or an atomic-action cache folder (drp extract).
        cache_dir: where raw videos are extracted (default: <logdir>-atomic).
        seq_len: video segment length T (Table 5).
        batch_size: clips per update, global over all DDP ranks (Table 5).
        lr: Adam learning rate (Table 5).
        adam_eps: Adam epsilon (IPV / DreamerV2).
        grad_clip: global gradient-norm clip (IPV / DreamerV2).
        steps: training iterations (Table 5: 6e5).
        schedule: the order of the two losses: sequential, joint or deconstruct
            (drp_models.pretrain_config).
        deconstruct_fraction: sequential: the share of the steps spent on L_MAE only.
        log_every: steps between metrics.jsonl / TensorBoard entries (means over them).
        save_every: steps between checkpoints.
        keep_checkpoints: newest checkpoints kept on disk.
        seed: seeds the weights, the masking and the clip sampler.
        amp: bf16 autocast on CUDA (float32 weights, the loss in float32).
        cpu_bf16: with ``amp``, bf16 autocast on CPU too, where the CPU computes bf16 natively
            (AMX / AVX512-BF16; elsewhere it is ignored). Attention stays in float32.
        device: default: cuda if available, else cpu.
        decode_fraction: fraction of each clip's frames whose image term of L_dyn (Eq. 6) is
            decoded: 1.0 is the paper's loss, below 1 an unbiased estimate at that fraction of
            the decoder's cost. None: the preset's (0.25 for small, 1.0 for paper).
        fused_adam: PyTorch's fused Adam kernel where available (the same update rule).
        keep_freed_memory: on CPU, keep freed memory for reuse (glibc: no mmap for large
            blocks, no heap trimming; drp_models.runtime.allocator), so that a step's
            temporaries are not page-faulted in anew.
        inplace_activations: the networks' ELUs computed in place (one activation kept for
            backward instead of two; the same function, drp_models.runtime.inplace).
        progress: a tqdm progress bar (rank 0).
    """

    preset: Annotated[str, OneOf(preset_names())] = "small"
    model: ModelConfig | None = None
    data: Text | None = None
    cache_dir: Text | None = None
    seq_len: PositiveInt = 25
    batch_size: PositiveInt = 16
    lr: PositiveFloat = 3e-4
    adam_eps: PositiveFloat = 1e-5
    grad_clip: PositiveFloat = 100.0
    steps: PositiveInt = 600_000
    schedule: Annotated[str, OneOf(SCHEDULES)] = "sequential"
    deconstruct_fraction: UnitFloat = 0.5
    log_every: PositiveInt = 100
    save_every: PositiveInt = 5000
    keep_checkpoints: PositiveInt = 2
    seed: NonNegativeInt = 0
    amp: bool = True
    cpu_bf16: bool = True
    device: Text | None = None
    decode_fraction: PositiveUnitFloat | None = None
    fused_adam: bool = True
    keep_freed_memory: bool = True
    inplace_activations: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)
        if self.decode_fraction is None:
            self.decode_fraction = PRESET_DECODE_FRACTION.get(self.preset, 1.0)

    def autocast(self, device: torch.device) -> AbstractContextManager:
        """The precision region of the losses on ``device`` (``amp``, ``cpu_bf16``)."""
        return autocast(device, cpu=self.cpu_bf16, enabled=self.amp)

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
        """Inverse of `to_dict`; an unknown key raises ValueError naming it."""
        if not isinstance(d, dict):
            raise ValueError(f"PretrainConfig.from_dict expects a dict, got {type(d).__name__}")
        d = dict(d)
        model = d.pop("model", None)
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"PretrainConfig: unknown keys {unknown}")
        return cls(**d, model=config_from_dict(model) if model is not None else None)


def stages_at(cfg: PretrainConfig, model_cfg: ModelConfig, step: int) -> tuple[str, ...]:
    """Which losses the update at ``step`` (0-based) optimizes under the run's schedule."""
    if model_cfg.action_source == "none":
        return RECOMPOSE  # the action-free baseline has no DAE to deconstruct with
    if cfg.schedule == "joint":
        return JOINT
    if cfg.schedule == "deconstruct":
        return DECONSTRUCT
    return DECONSTRUCT if step < round(cfg.deconstruct_fraction * cfg.steps) else RECOMPOSE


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
