"""Hyperparameters of DRP fine-tuning (Algorithm 2) in one dataclass.

Every fine-tuning value of the paper's Table 5 is a named field whose default is the paper's
value for Meta-World; :meth:`FinetuneConfig.for_env` switches to the DMCR values where the table
differs (prefill, intrinsic weight, batch size) and adds the IPV facts DRP says it follows
(docs/paper.md: KL balance 0.8, free nats 1.0 on DMCR, Adam eps 1e-5, grad clip 100, ...).

The Action-Specific Dynamics Model's RSSM is the section ``rssm`` (a
:class:`drp_models.config.RSSMConfig`, the same class as the pre-trained model's). Presets,
benchmark defaults and overrides are all assignments of the one syntax of
:mod:`drp_models.overrides`: ``field=value`` and ``rssm.field=value``.

Each field's type and range is declared once, in its annotation (``seq_len: PositiveInt``,
:mod:`drp_envs.config_fields`), and checked whenever a config is built: by the Python API,
``--set``, or a config read back from a run folder, a bad value is a one-line ``ValueError``
naming the field.

Presets (``for_env(env_id, preset)``):

- ``"paper"``: the field defaults (Table 5 + IPV sizes: ASDM RSSM deter 1024, 32 x 32 discrete
  latents, 4 x 400 ELU actor/critic/reward heads).
- ``"small"``: runs on two CPU cores. It changes exactly the fields in :data:`SMALL_PRESET`:
  ASDM RSSM (deter/hidden 200, 16 x 16 latents), adapter width, heads (2 x 200), conv depth 16 of
  the context encoder/decoder (and of the scratch image encoder), batch 16 and sequence length 32,
  the image terms of Eq. 8-9 estimated on a quarter of each sequence's frames
  (``decode_fraction``), L_MAE^ft (Eq. 7) on a quarter of the batch's sequences
  (``mae_fraction``) and imagination from half of the posterior states
  (``imagine_fraction``). Everything else (learning rates, horizon, discount, prefill, ...) stays
  at the paper's value.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Any

from drp_envs.config_fields import (
    NonNegativeFloat,
    NonNegativeInt,
    OneOf,
    PositiveFloat,
    PositiveInt,
    PositiveUnitFloat,
    UnitFloat,
    UnitFloatBelowOne,
    check_fields,
)
from drp_models.config import RSSMConfig
from drp_models.overrides import override

BENCHMARKS = ("metaworld", "dmcr")
PRESETS = ("paper", "small", "tiny")
Z_GRADS = ("detached", "stack")
DECODER_INITS = ("fresh", "pretrained")


@dataclass
class FinetunePerformance:
    """How a fine-tuning run computes, not what: switches of speed and memory that keep every
    loss the same function (bf16 changes its rounding only). The section ``performance`` of
    :class:`FinetuneConfig`, set as ``performance.amp=false`` or, as in configs of earlier
    versions, ``amp=false``."""

    amp: bool = True  # bf16 autocast on CUDA (and on CPU where cpu_bf16 says)
    # bf16 autocast of imagination + actor-critic on CPUs with native bf16 (AMX / AVX512-BF16;
    # ignored elsewhere).
    cpu_bf16: bool = True
    # bf16 autocast of the world-model losses too on such CPUs (float32 weights, attention in
    # float32; docs/speed.md has its speed and learning checks).
    cpu_bf16_world_model: bool = True
    fused_adam: bool = True  # PyTorch's fused Adam kernel where available (same update rule)
    # On CPU, keep freed memory for reuse (glibc: no mmap for large blocks, no heap trimming;
    # drp_models.runtime.allocator): the update's temporaries are not page-faulted in anew.
    keep_freed_memory: bool = True
    # The networks' ELUs computed in place: one activation kept for backward instead of two,
    # the same function (drp_models.runtime.inplace; docs/speed.md).
    inplace_activations: bool = True
    memory_check: bool = True  # refuse a run whose update cannot fit (agents/run/memory.py)

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)


@dataclass
class FinetuneConfig:
    """Everything the fine-tuning run needs besides the environment and the pre-trained model.

    Field groups: Table 5 (fine-tuning with MBRL), IPV facts, slow fine-tuning of the pre-trained
    stack (Eq. 7, 8), ASDM / adapter / context sizes, intrinsic bonus, run bookkeeping, update
    cost; how the run computes is the section ``performance`` (:class:`FinetunePerformance`).
    """

    # "metaworld" | "dmcr" (set by for_env from the env id)
    benchmark: Annotated[str, OneOf(BENCHMARKS)] = "metaworld"

    # --- Table 5: fine-tuning with MBRL ---------------------------------------------------
    # observation size 64 x 64 x 3, pixels rescaled to [-0.5, 0.5] (the conv stack reads 64)
    image_size: Annotated[int, OneOf((64,))] = 64
    seq_len: PositiveInt = 50  # trajectory segment length T
    prefill: NonNegativeInt = 5000  # random exploration: 5000 env steps Meta-World, 1000 DMCR
    replay_capacity: PositiveInt = 1_000_000
    train_every: PositiveInt = 5  # training frequency: one update every 5 env steps
    beta_s: NonNegativeFloat = 1.0  # action-conditional KL weight
    beta_r: NonNegativeFloat = 1.0  # representative reward predictor weight
    intrinsic_weight: NonNegativeFloat = 1.0  # lambda: 1.0 Meta-World, 0.1 DMCR
    horizon: PositiveInt = 15  # imagination horizon H
    discount: UnitFloat = 0.99  # gamma
    lambda_: UnitFloat = 0.95  # lambda-target discount
    entropy: NonNegativeFloat = 1e-4  # entropy regularisation eta
    batch_size: PositiveInt = 50  # 50 Meta-World, 16 DMCR
    model_lr: PositiveFloat = 3e-4  # world model (Adam)
    actor_lr: PositiveFloat = 8e-5  # actor (Adam)
    critic_lr: PositiveFloat = 8e-5  # critic (Adam)
    eval_episodes: PositiveInt = 10

    # --- IPV facts (docs/paper.md) -----------------------------------------------------------
    adam_eps: PositiveFloat = 1e-5
    grad_clip: PositiveFloat = 100.0
    warmup_updates: NonNegativeInt = 100
    eval_every: PositiveInt = 10_000  # env steps
    target_update_every: PositiveInt = 100  # updates between copies of the critic into its target
    actor_layers: PositiveInt = 4
    actor_units: PositiveInt = 400
    critic_layers: PositiveInt = 4
    critic_units: PositiveInt = 400

    # --- slow fine-tuning of the pre-trained stack ---------------------------------------
    dae_lr: PositiveFloat = 1e-4  # Eq. 7: L_MAE^ft on the DAE
    # Eq. 8: L_dyn^ft on the latent dynamics model (+ its enc/dec)
    dynamics_lr: PositiveFloat = 3e-5
    # a re-initialised latent dynamics model (variant no-dyn) learns at model_lr instead.
    # "stack": L_action's gradient also trains the stack through z_t (as APV / IPV train their
    # pre-trained encoder and action-free RSSM), at the stack's own rates above; "detached":
    # z_t enters the ASDM detached (the stack moves by Eq. 7, 8 only). Chosen by measurement
    # on the learning benchmark (docs/learning.md).
    z_grad: Annotated[str, OneOf(Z_GRADS)] = "stack"
    # a^agg reads its episode's block of this many steps (pre-training T)
    agg_window: PositiveInt = 25

    # --- Action-Specific Dynamics Model (Eq. 9) --------------------------------------------
    # its RSSM: IPV sizes, KL balance 0.8, free nats 1.0 on DMCR (BENCHMARK_DEFAULTS), 0 else
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    reward_layers: NonNegativeInt = 4
    reward_units: PositiveInt = 400
    cnn_depth: PositiveInt = 48  # context encoder / decoder (and the scratch image encoder)
    use_image_embed: bool = False  # DMCR: the ASDM also reads the image embedding
    adapter_dim: PositiveInt = 1024  # output width of the Adapter (the ASDM's observation input)
    adapter_group_dim: PositiveInt = 64  # width of one stochastic-group token inside the Adapter
    adapter_heads: PositiveInt = 4
    # fraction of context key/value tokens dropped in training
    context_drop: UnitFloatBelowOne = 0.75
    context_heads: PositiveInt = 4
    # Where the ASDM's image decoder p(o_t | s_t, c) of Eq. 9 starts (variants with a latent
    # dynamics model under the ASDM): "pretrained" (Algorithm 2 line 1) a copy of the latent
    # dynamics model's decoder, and context encoder where it has one; "fresh" a new context
    # decoder (Algorithm 2 line 2's randomly initialised ASDM parts). docs/learning.md has the
    # measurement behind the default.
    decoder_init: Annotated[str, OneOf(DECODER_INITS)] = "fresh"

    # --- return normalisation (DreamerV3; agents/model/behavior.py) -----------------------------
    return_norm: bool = True  # divide the actor's returns by max(1, EMA 5-95 percentile range)
    return_norm_decay: UnitFloat = 0.99
    return_norm_low: UnitFloat = 0.05
    return_norm_high: UnitFloat = 0.95
    return_norm_limit: PositiveFloat = 1.0

    # --- actor distribution -------------------------------------------------------------------
    actor_init_std: PositiveFloat = 1.0
    actor_min_std: NonNegativeFloat = 0.1

    # --- intrinsic bonus (APV/IPV, agents/model/intrinsic.py) -------------------------------------
    intrinsic_proj_dim: PositiveInt = 128
    intrinsic_k: PositiveInt = 16
    intrinsic_queue: PositiveInt = 4096
    intrinsic_avg_window: PositiveInt = 5

    # --- run bookkeeping ------------------------------------------------------------------------
    checkpoint_every: PositiveInt = 10_000  # env steps (and always at the end of train())
    log_every: PositiveInt = 1000  # env steps between training-metric log lines
    eval_video: bool = True  # write an mp4 of the first evaluation episode
    # override the training env's episode length (None: the env's)
    episode_steps: PositiveInt | None = None
    eval_episode_steps: PositiveInt | None = None  # override the evaluation episode length

    # --- how the run computes (speed and memory, not the method): section ``performance`` ---
    performance: FinetunePerformance = field(default_factory=lambda: FinetunePerformance())

    # --- update cost (docs/costs.md) ------------------------------------------------------------
    # Fraction of each sequence's frames whose image term (Eq. 8 and 9) is decoded; the rest
    # of the losses use every frame. 1.0 is the paper's loss; below 1 an unbiased estimate.
    decode_fraction: PositiveUnitFloat = 1.0
    # Fraction of the batch's sequences whose L_MAE^ft (Eq. 7) is computed (a random subset
    # each update); a^agg and the other losses use every sequence. 1.0 is the paper's loss.
    mae_fraction: PositiveUnitFloat = 1.0
    # Fraction of the posterior states (B x T) that imagination starts from (a random subset
    # each update). 1.0 is DreamerV2's: every state.
    imagine_fraction: PositiveUnitFloat = 1.0

    def __post_init__(self) -> None:
        # every field's type and range, from its annotation (drp_envs.config_fields); then the
        # rules between fields
        check_fields(self)
        if self.return_norm_low >= self.return_norm_high:
            raise ValueError(f"FinetuneConfig.return_norm_low ({self.return_norm_low}) must be "
                             f"below return_norm_high ({self.return_norm_high})")
        if self.adapter_dim % self.adapter_heads or self.adapter_group_dim % self.adapter_heads:
            raise ValueError(
                f"adapter_dim ({self.adapter_dim}) and adapter_group_dim "
                f"({self.adapter_group_dim}) must be divisible by adapter_heads "
                f"({self.adapter_heads})"
            )

    @classmethod
    def for_env(cls, env_id: str, preset: str = "small", **overrides: Any) -> FinetuneConfig:
        """The benchmark's Table 5 defaults for ``env_id``, then ``preset``, then ``overrides``.

        ``overrides`` are ``field=value`` assignments, the fields of the ``rssm`` section as
        ``**{"rssm.deter": 200}``; values may be strings (as from a command line ``--set
        key=value``), read by the field's type (:mod:`drp_models.overrides`). An unknown field
        or preset raises ``ValueError``.
        """
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
        benchmark = benchmark_of(env_id)
        values: dict[str, Any] = {"benchmark": benchmark, **BENCHMARK_DEFAULTS[benchmark],
                                  **_PRESET_FIELDS[preset], **canonical_names(overrides)}
        return override(cls(), values, where="")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of every field."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> FinetuneConfig:
        """Inverse of :meth:`to_dict` (unknown keys raise ``ValueError``); reads the configs of
        runs saved before the ``rssm`` and ``performance`` sections too, whose fields were
        top-level."""
        values = dict(values)
        sections = {}
        for name, legacy in (("rssm", LEGACY_RSSM_FIELDS),
                             ("performance", LEGACY_PERFORMANCE_FIELDS)):
            part = dict(values.pop(name, None) or {})
            part.update({key: values.pop(key) for key in legacy if key in values})
            sections.update({f"{name}.{k}": v for k, v in part.items()})
        return override(cls(), {**values, **sections}, where="")


# Fields of the ASDM's RSSM that configs of earlier versions held at the top level.
LEGACY_RSSM_FIELDS = ("deter", "hidden", "stoch", "classes", "kl_balance", "free_nats")
# The fields of FinetunePerformance, which earlier versions held at the top level: assignments
# may still name them so (``--set amp=false``).
LEGACY_PERFORMANCE_FIELDS = tuple(f.name for f in dataclasses.fields(FinetunePerformance))


def canonical_names(assignments: dict[str, Any]) -> dict[str, Any]:
    """``assignments`` with the top-level names of earlier versions' performance switches
    (``amp``) as the section's (``performance.amp``)."""
    return {(f"performance.{key}" if key in LEGACY_PERFORMANCE_FIELDS else key): value
            for key, value in assignments.items()}


# Values of Table 5 / IPV that differ between the two benchmarks.
BENCHMARK_DEFAULTS: dict[str, dict[str, Any]] = {
    "metaworld": {"prefill": 5000, "intrinsic_weight": 1.0, "batch_size": 50,
                  "rssm.free_nats": 0.0, "use_image_embed": False},
    "dmcr": {"prefill": 1000, "intrinsic_weight": 0.1, "batch_size": 16, "rssm.free_nats": 1.0,
             "use_image_embed": True},
}

# The only fields the "small" preset changes (on top of the benchmark's defaults).
SMALL_PRESET: dict[str, Any] = {
    "rssm.deter": 200, "rssm.hidden": 200, "rssm.stoch": 16, "rssm.classes": 16,
    "actor_layers": 2, "actor_units": 200, "critic_layers": 2, "critic_units": 200,
    "reward_layers": 2, "reward_units": 200,
    "cnn_depth": 16, "adapter_dim": 200, "adapter_group_dim": 32, "adapter_heads": 4,
    "context_heads": 2, "batch_size": 16, "seq_len": 32,
    # CPU budget (docs/costs.md): decode a quarter of each sequence's frames for the image
    # terms, score L_MAE^ft on a quarter of the batch's sequences, imagine from half the states
    "decode_fraction": 0.25, "mae_fraction": 0.25, "imagine_fraction": 0.5,
}


# Smoke-test sizes (tests, CI): every network a few units wide, a batch of 2 short sequences.
TINY_PRESET: dict[str, Any] = {
    "rssm.deter": 16, "rssm.hidden": 16, "rssm.stoch": 4, "rssm.classes": 4, "cnn_depth": 4,
    "reward_units": 16, "reward_layers": 1, "actor_units": 16, "actor_layers": 1,
    "critic_units": 16, "critic_layers": 1, "adapter_dim": 16, "adapter_group_dim": 8,
    "adapter_heads": 2, "context_heads": 2, "horizon": 3, "batch_size": 2, "seq_len": 4,
}
_PRESET_FIELDS: dict[str, dict[str, Any]] = {"paper": {}, "small": SMALL_PRESET,
                                             "tiny": TINY_PRESET}


def benchmark_of(env_id: str) -> str:
    """``"metaworld"`` or ``"dmcr"`` for a registered DRP env id (by its entry point).

    Ids that are not DRP environments count as DMCR-like (score = mean return)."""
    import gymnasium as gym

    import drp_envs  # noqa: F401  (registers the DRP/* ids)
    from drp_envs.registration import DMCR_TASKS, METAWORLD_TASKS

    if not isinstance(env_id, str):
        raise ValueError(f"env_id must be a string, got {type(env_id).__name__}")
    if env_id in METAWORLD_TASKS:
        return "metaworld"
    if env_id in DMCR_TASKS:
        return "dmcr"
    spec = gym.registry.get(env_id)
    entry = str(getattr(spec, "entry_point", "")) if spec is not None else ""
    return "metaworld" if "metaworld" in entry.lower() else "dmcr"


__all__ = ["BENCHMARKS", "PRESETS", "SMALL_PRESET", "TINY_PRESET", "BENCHMARK_DEFAULTS",
           "FinetuneConfig", "FinetunePerformance", "benchmark_of", "canonical_names"]
