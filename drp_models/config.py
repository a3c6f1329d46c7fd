"""Model configuration: dataclasses for the DAE, the RSSM, the image encoder/decoder, and presets.

Every model hyperparameter of Table 5 (supplementary) and of the IPV setup DRP follows
(docs/paper.md) is a named field whose default is the paper's value. Two presets:

- ``"paper"``: the defaults (K=16, P=16, L=6, rho=0.5; RSSM deter/hidden 1024, 32 x 32 discrete
  latents; Dreamer conv widths 48-96-192-384).
- ``"small"``: sized to train on two CPU cores in minutes. DAE dim 64, depth 2, 4 heads (MAE
  decoder dim 32, depth 1, 2 heads); RSSM deter 200, hidden 200, 16 x 16 discrete latents
  (DreamerV1/V2 small-world-model sizes); conv depth 16 (widths 16-32-64-128). K, P, rho and the
  image size stay at the paper values so that the same atomic-action data feeds both presets.

Each field's type and range is declared in its annotation and checked when the config is built
(:mod:`drp_envs.config_fields`): a bad value is a one-line ``ValueError`` naming the field.

The pre-training optimisation settings of Table 5 (T=25, batch 16, Adam lr 3e-4, 6e5 iterations)
live in ``drp_models.pretrain_config.PretrainConfig``, so that a weights file's config describes
the network only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from drp_envs.config_fields import (
    NonNegativeFloat,
    OneOf,
    PositiveFloat,
    PositiveInt,
    Range,
    UnitFloat,
    UnitFloatBelowOne,
    check_fields,
)
from drp_models.overrides import override

ActionSource = Literal["mat", "none"]
ACTION_SOURCES: tuple[str, ...] = ("mat", "none")


@dataclass
class DAEConfig:
    """Dual-Attention Encoder and its MAE decoder (Section 9, Eq. 5, 13-19; Table 5)."""

    # K, number of tracked keypoints / atomic actions per frame (Table 5)
    num_points: PositiveInt = 16
    patch_size: PositiveInt = 16  # P, local optical-flow patch size (Table 5)
    dim: PositiveInt = 256  # d, token width
    depth: PositiveInt = 6  # L, number of Dual-Attention Blocks (Table 5)
    heads: PositiveInt = 8
    mlp_ratio: PositiveFloat = 4.0
    max_steps: PositiveInt = 64  # length of the learned temporal embedding (>= clip length T=25)
    # rho, MAE mask ratio over the valid tokens of a frame (Table 5), in (0, 1)
    mask_ratio: Annotated[float, Range(0, 1, low_open=True, high_open=True)] = 0.5
    decoder_dim: PositiveInt = 128
    decoder_depth: PositiveInt = 2
    decoder_heads: PositiveInt = 4
    # Flow arrives in pixels (o_{t-1} -> o_t at 64 x 64, typically a few pixels); tokens and MAE
    # targets use flow / flow_scale. 1.0 keeps pixel units; set it from data statistics if wanted.
    flow_scale: PositiveFloat = 1.0
    coord_frequencies: PositiveInt = 8  # Fourier frequencies of the (x, y) coordinate embedding
    use_coord_emb: bool = True  # ablation "w/o Coord. Emb." (Section 11.1)
    use_temp_emb: bool = True  # ablation "w/o Temp. Emb." (Section 11.1)
    use_intra: bool = True  # ablation "w/o Intra-Atten"
    use_inter: bool = True  # ablation "w/o Inter-Atten"
    # Ablation "Global Flow": one token per frame holding the whole flow field resized to P x P
    # (made by the extractor). It implies num_points = 1, which __post_init__ sets.
    global_flow: bool = False

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)
        if self.global_flow:
            self.num_points = 1
        if self.dim % self.heads:
            raise ValueError(
                f"DAEConfig.dim ({self.dim}) must be divisible by heads ({self.heads})"
            )
        if self.decoder_dim % self.decoder_heads:
            raise ValueError(
                f"DAEConfig.decoder_dim ({self.decoder_dim}) must be divisible by decoder_heads "
                f"({self.decoder_heads})"
            )

    @property
    def patch_numel(self) -> int:
        """Number of floats in one flattened atomic-action patch (P * P * 2)."""
        return self.patch_size * self.patch_size * 2


@dataclass
class RSSMConfig:
    """DreamerV2-style RSSM with discrete latents (IPV sizes, docs/paper.md)."""

    deter: PositiveInt = 1024  # GRU state size
    hidden: PositiveInt = 1024  # width of the MLP layers around the GRU
    stoch: PositiveInt = 32  # number of categorical latent variables
    classes: PositiveInt = 32  # classes per categorical variable
    kl_balance: UnitFloat = 0.8  # DreamerV2 KL balancing alpha (weight of the prior-side term)
    free_nats: NonNegativeFloat = 0.0  # 0 for pre-training and Meta-World, 1.0 for DMCR
    # uniform mixture in the categorical probabilities (0 = DreamerV2)
    unimix: UnitFloatBelowOne = 0.0
    layer_norm: bool = True  # LayerNorm GRU and LayerNorm in the MLP layers

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)

    @property
    def stoch_dim(self) -> int:
        """Size of the flattened one-hot stochastic state (stoch * classes)."""
        return self.stoch * self.classes


@dataclass
class ImageConfig:
    """Conv image encoder/decoder (DreamerV2 stack; Table 5 image size 64 x 64 x 3)."""

    image_size: Annotated[int, OneOf((64,))] = 64
    channels: PositiveInt = 3
    cnn_depth: PositiveInt = 48  # conv widths cnn_depth * (1, 2, 4, 8)

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range; image_size 64: the DreamerV2 stack


@dataclass
class ModelConfig:
    """The whole pre-trained bundle: DAE + MAE decoder, latent dynamics model, image enc/dec."""

    dae: DAEConfig = field(default_factory=DAEConfig)
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    # "mat": the RSSM's action is a^agg from [MAT] (DRP, Eq. 6); "none": action-free (IPV baseline).
    action_source: Annotated[str, OneOf(ACTION_SOURCES)] = "mat"
    kl_weight: NonNegativeFloat = 1.0  # beta_z (Table 5)
    # weight of L_MAE in joint pre-training (L = w * L_MAE + L_dyn)
    mae_weight: NonNegativeFloat = 1.0
    # False: L_dyn gradients flow into the DAE through a^agg in joint training (default).
    # True: a^agg is detached before the RSSM, so only L_MAE trains the DAE.
    detach_agg: bool = False
    # IPV's pre-training: the latent dynamics model's image decoder also reads one context frame
    # of the clip by cross-attention (drp_models/context.py). DRP's Eq. 6 has no context.
    context: bool = False
    context_heads: PositiveInt = 4  # attention heads of the context cross-attention
    context_drop: UnitFloatBelowOne = 0.75  # fraction of context tokens dropped in training (IPV)

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type and range (drp_envs.config_fields)
        if self.context and (2 * self.image.cnn_depth) % self.context_heads:
            raise ValueError(f"ModelConfig.context_heads ({self.context_heads}) must divide "
                             f"2 * image.cnn_depth ({2 * self.image.cnn_depth})")

    @property
    def action_dim(self) -> int:
        """Width of the RSSM action input: the DAE width for "mat", 0 for action-free."""
        return self.dae.dim if self.action_source == "mat" else 0


# The paper's ablations of the pre-trained model (Section 11.1 and the main paper), each as the
# assignments (drp_models.overrides) that switch it on: `drp pretrain --ablation NAME`, and the
# fine-tuning variants of the same names (agents/model/variants.py), read them here.
ABLATIONS: dict[str, dict[str, Any]] = {
    "no-coord-emb": {"dae.use_coord_emb": False},  # DRP w/o Coord. Emb.
    "no-temp-emb": {"dae.use_temp_emb": False},  # DRP w/o Temp. Emb.
    "no-intra": {"dae.use_intra": False},  # w/o Intra-Atten
    "no-inter": {"dae.use_inter": False},  # w/o Inter-Atten
    "global-flow": {"dae.global_flow": True},  # Global Flow: one whole-field token per frame
    "action-free": {"action_source": "none"},  # APV / IPV: action-free latent model
    "context": {"context": True},  # IPV: its decoder reads a context frame (with action-free)
}
# The DAE switches the ablations turn, at their values in the full DRP model.
DAE_SWITCHES: dict[str, bool] = {
    key.removeprefix("dae."): getattr(DAEConfig(), key.removeprefix("dae."))
    for switches in ABLATIONS.values() for key in switches if key.startswith("dae.")
}


def apply_ablation(cfg: ModelConfig, name: str) -> ModelConfig:
    """A copy of ``cfg`` with one of `ABLATIONS` switched on."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; known: {', '.join(ABLATIONS)}")
    return override(cfg, ABLATIONS[name], where=f"ablation {name}:")


def _small() -> ModelConfig:
    return ModelConfig(
        dae=DAEConfig(dim=64, depth=2, heads=4, decoder_dim=32, decoder_depth=1, decoder_heads=2),
        rssm=RSSMConfig(deter=200, hidden=200, stoch=16, classes=16),
        image=ImageConfig(cnn_depth=16),
    )


_PRESETS = {"paper": ModelConfig, "small": _small}


def preset_names() -> tuple[str, ...]:
    """Names accepted by :func:`get_preset`."""
    return tuple(_PRESETS)


def get_preset(name: str) -> ModelConfig:
    """Return a fresh :class:`ModelConfig` for a named preset ("paper" or "small")."""
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(_PRESETS)}")
    return _PRESETS[name]()


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain-dict (JSON-serialisable) form of a config dataclass."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise ValueError(f"expected a config dataclass instance, got {type(cfg).__name__}")
    return dataclasses.asdict(cfg)


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a dict, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; expected a subset of {sorted(known)}")
    return cls(**data)


def config_from_dict(d: dict[str, Any]) -> ModelConfig:
    """Inverse of :func:`config_to_dict` for :class:`ModelConfig`; missing keys take defaults."""
    if not isinstance(d, dict):
        raise ValueError(f"config_from_dict expects a dict, got {type(d).__name__}")
    d = dict(d)
    parts = {
        "dae": _build(DAEConfig, d.pop("dae", {}), "ModelConfig.dae"),
        "rssm": _build(RSSMConfig, d.pop("rssm", {}), "ModelConfig.rssm"),
        "image": _build(ImageConfig, d.pop("image", {}), "ModelConfig.image"),
    }
    return _build(ModelConfig, {**d, **parts}, "ModelConfig")
