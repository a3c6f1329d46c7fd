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
from dataclasses import dataclass, field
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
# Of the section ``performance``, every field but fused_adam.
APPLIED_ON_RESUME = ("steps", "log_every", "save_every", "keep_checkpoints", "progress",
                     "device", "validate_every", "validate_clips", "snapshot_every",
                     "performance.amp",
                     "performance.cpu_bf16", "performance.keep_freed_memory",
                     "performance.inplace_activations")
SCHEDULES = ("sequential", "joint", "deconstruct")
# decode_fraction when none is given: the small preset decodes a quarter of each clip's frames
# for L_dyn's image term, as its fine-tuning does (docs/speed.md has the learning check); the
# paper preset every frame.
PRESET_DECODE_FRACTION = {"small": 0.25, "paper": 1.0}
DECONSTRUCT = ("deconstruct",)
RECOMPOSE = ("recompose",)
JOINT = ("deconstruct", "recompose")


@dataclass
class PretrainPerformance:
    """How a pre-training run computes, not what: switches of speed and memory that keep both
    losses the same functions (bf16 changes their rounding only). The section ``performance``
    of :class:`PretrainConfig`; ``drp pretrain`` has an option for each field (``--no-amp``,
    ``--no-cpu-bf16``, ...), and the configs of earlier versions, which held these fields at
    the top level, are read into it (:meth:`PretrainConfig.from_dict`)."""

    amp: bool = True  # bf16 autocast on CUDA (float32 weights, the loss in float32)
    # With amp, bf16 autocast on CPU too, where the CPU computes bf16 natively (AMX /
    # AVX512-BF16; ignored elsewhere). Attention stays in float32.
    cpu_bf16: bool = True
    fused_adam: bool = True  # PyTorch's fused Adam kernel where available (same update rule)
    # On CPU, keep freed memory for reuse (glibc: no mmap for large blocks, no heap trimming;
    # drp_models.runtime.allocator): a step's temporaries are not page-faulted in anew.
    keep_freed_memory: bool = True
    # The networks' ELUs computed in place: one activation kept for backward instead of two,
    # the same function (drp_models.runtime.inplace).
    inplace_activations: bool = True

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)


# The fields of PretrainPerformance, which earlier versions held at the top level of the config.
LEGACY_PERFORMANCE_FIELDS = tuple(f.name for f in dataclasses.fields(PretrainPerformance))


@dataclass
class PretrainConfig:
    """Everything one pre-training run needs; Table 5 values are the defaults.

    ``drp pretrain`` has an option for each field but ``model`` (``--seq-len``, ``--steps``,
    ...) and for each of the section ``performance`` (``--no-amp``, ...), with these texts as
    its help (drp_models.overrides.add_field_options); the model config comes from
    ``--preset``, ``--ablation`` and ``--set section.field=value``.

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
        validate_every: steps between validation passes on the held-out split of the corpus
            (its ``split.json``; drp_models.pretrain_validation), and at the first and the last
            step; 0: never. A corpus without a split trains on every video, unvalidated.
        validate_clips: windows of each part of the split (train, held-out episodes, held-out
            sources) a validation pass computes both losses on.
        snapshot_every: steps between snapshots of the weights, each a bundle of its own
            (``<logdir>/snapshots/step-<N>``, loadable as the final weights are), so that what
            a run gives can be measured against its steps; 0: none.
        seed: seeds the weights, the masking and the clip sampler.
        device: default: cuda if available, else cpu.
        decode_fraction: fraction of each clip's frames whose image term of L_dyn (Eq. 6) is
            decoded: 1.0 is the paper's loss, below 1 an unbiased estimate at that fraction of
            the decoder's cost. None: the preset's (0.25 for small, 1.0 for paper).
        progress: a tqdm progress bar (rank 0).
        performance: how the run computes (:class:`PretrainPerformance`).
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
    validate_every: NonNegativeInt = 500
    validate_clips: PositiveInt = 32
    snapshot_every: NonNegativeInt = 0
    seed: NonNegativeInt = 0
    device: Text | None = None
    decode_fraction: PositiveUnitFloat | None = None
    progress: bool = True
    # --- how the run computes (speed and memory, not the method): section ``performance`` ---
    performance: PretrainPerformance = field(default_factory=lambda: PretrainPerformance())

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)
        if self.decode_fraction is None:
            self.decode_fraction = PRESET_DECODE_FRACTION.get(self.preset, 1.0)

    def autocast(self, device: torch.device) -> AbstractContextManager:
        """The precision region of the losses on ``device`` (``amp``, ``cpu_bf16``)."""
        speed = self.performance
        return autocast(device, cpu=speed.cpu_bf16, enabled=speed.amp)

    def model_config(self) -> ModelConfig:
        """The model config of the run: ``model`` if given, else the preset's."""
        return self.model if self.model is not None else get_preset(self.preset)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the model config resolved), as written to the run's config.json."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
             if f.name not in ("model", "performance")}
        d["performance"] = dataclasses.asdict(self.performance)
        d["model"] = config_to_dict(self.model_config())
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PretrainConfig:
        """Inverse of `to_dict`; an unknown key raises ValueError naming it. Reads the configs
        of runs saved before the section ``performance`` too, whose fields were top-level."""
        if not isinstance(d, dict):
            raise ValueError(f"PretrainConfig.from_dict expects a dict, got {type(d).__name__}")
        d = with_performance_section(d)
        model = d.pop("model", None)
        performance = d.pop("performance")
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        unknown += sorted(f"performance.{k}" for k in set(performance) - set(
            LEGACY_PERFORMANCE_FIELDS))
        if unknown:
            raise ValueError(f"PretrainConfig: unknown keys {unknown}")
        return cls(**d, model=config_from_dict(model) if model is not None else None,
                   performance=PretrainPerformance(**performance))


def with_performance_section(d: dict[str, Any]) -> dict[str, Any]:
    """A copy of the config dict ``d`` whose performance switches sit in its section
    ``performance``, wherever ``d`` (from this version or an earlier one) held them."""
    d = dict(d)
    section = dict(d.pop("performance", None) or {})
    section.update({key: d.pop(key) for key in LEGACY_PERFORMANCE_FIELDS if key in d})
    d["performance"] = section
    return d


def _flat(d: dict[str, Any]) -> dict[str, Any]:
    """The config dict ``d`` with its section as ``performance.<field>`` keys, model left out."""
    d = with_performance_section(d)
    flat = {k: v for k, v in d.items() if k not in ("model", "performance")}
    flat.update({f"performance.{k}": v for k, v in d["performance"].items()})
    return flat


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
    stored, given = _flat(stored), _flat(cfg.to_dict())
    applied, problems = {}, []
    for name in sorted(given):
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
