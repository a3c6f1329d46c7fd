"""The fine-tuning variants: DRP itself, its baselines and the paper's ablations, one flag each.

A :class:`Variant` says what the fine-tuning stack is built from: whether a pre-trained bundle is
needed and which of its config switches it must have, whether the latent dynamics model keeps its
pre-trained weights, which projection bridges it to the ASDM, and what the environment must emit.
:func:`check_pretrained_config` and :func:`check_observation_space` run before any training and
raise ``ValueError`` naming what does not match.

========================  =============================================================
name                      meaning
========================  =============================================================
``drp`` (default)         pre-trained DAE + latent dynamics model, Adapter (the paper)
``scratch``               Dreamer without pre-training: the ASDM reads its own ConvEncoder
``ipv``                   IPV: action-free pre-trained latent model, no DAE
``no-dyn``                "w/o dyn.": pre-trained DAE, latent dynamics model re-initialised
``no-coord-emb``          "w/o Coord. Emb.": DAE pre-trained without coordinate embedding
``no-temp-emb``           "w/o Temp. Emb.": DAE pre-trained without temporal embedding
``no-intra``              "w/o Intra-Atten": DAE pre-trained without intra-frame attention
``no-inter``              "w/o Inter-Atten": DAE pre-trained without inter-frame attention
``global-flow``           "Global Flow": one whole-frame flow token; env in global mode
``mlp-adapter``           "MLP Projection": the Adapter replaced by an MLP projection
========================  =============================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gymnasium import spaces

ATOMIC_KEYS = ("atomic_flow", "atomic_coords", "atomic_mask")

# The DAE switches of drp_models.config.DAEConfig and their values in a full DRP model.
DAE_SWITCHES: dict[str, bool] = {
    "use_coord_emb": True,
    "use_temp_emb": True,
    "use_intra": True,
    "use_inter": True,
    "global_flow": False,
}


@dataclass(frozen=True)
class Variant:
    """One baseline or ablation of the fine-tuning stage.

    Attributes:
        name: the id used on the command line.
        description: one line for ``--help`` and error messages.
        pretrained: a pre-trained DRP bundle is required.
        action_source: the ``ModelConfig.action_source`` the bundle must have ("mat" or "none").
        dae_switches: DAEConfig switches the bundle must have (the rest at the DRP values).
        reinit_dynamics: re-initialise the latent dynamics model (and its image enc/dec).
        adapter: "adapter" (Section 11.2), "mlp" (MLP projection) or "identity" (IPV: the
            pre-trained feature is the ASDM's observation input as is).
        needs_atomic: the environment must emit atomic-action observations.
        env_kwargs: keyword arguments for ``gym.make`` (e.g. the global-flow extractor mode).
        weights: the shipped pre-trained weights made for this variant (a name for
            ``drp_models.load_pretrained``), used when no other weights are given.
    """

    name: str
    description: str
    pretrained: bool = True
    action_source: str = "mat"
    dae_switches: dict[str, bool] = field(default_factory=dict)
    reinit_dynamics: bool = False
    adapter: str = "adapter"
    needs_atomic: bool = True
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    weights: str | None = "drp-small-sim"

    @property
    def uses_dae(self) -> bool:
        """Whether the pre-trained DAE takes part (its a^agg drives the latent dynamics)."""
        return self.pretrained and self.action_source == "mat"

    def required_switches(self) -> dict[str, bool]:
        """Every DAE switch and the value the pre-trained bundle must have for this variant."""
        return {**DAE_SWITCHES, **self.dae_switches}


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("drp", "DRP: pre-trained DAE + latent dynamics model, Adapter"),
        Variant("scratch", "Dreamer from scratch: no pre-training, the ASDM reads a fresh "
                "ConvEncoder", pretrained=False, action_source="none", adapter="identity",
                needs_atomic=False),
        Variant("ipv", "IPV: action-free pre-trained latent model (no DAE)",
                action_source="none", adapter="identity", needs_atomic=False),
        Variant("no-dyn", "w/o dyn.: pre-trained DAE, latent dynamics model re-initialised",
                reinit_dynamics=True),
        Variant("no-coord-emb", "w/o Coord. Emb.: DAE pre-trained without coordinate embedding",
                dae_switches={"use_coord_emb": False}),
        Variant("no-temp-emb", "w/o Temp. Emb.: DAE pre-trained without temporal embedding",
                dae_switches={"use_temp_emb": False}),
        Variant("no-intra", "w/o Intra-Atten: DAE pre-trained without intra-frame attention",
                dae_switches={"use_intra": False}),
        Variant("no-inter", "w/o Inter-Atten: DAE pre-trained without inter-frame attention",
                dae_switches={"use_inter": False}),
        Variant("global-flow", "Global Flow: one whole-frame flow token per frame",
                dae_switches={"global_flow": True}, env_kwargs={"atomic_mode": "global"}),
        Variant("mlp-adapter", "MLP Projection: the Adapter replaced by an MLP projection",
                adapter="mlp"),
    )
}


def get_variant(name: str) -> Variant:
    """The variant called ``name``; an unknown name raises ``ValueError`` listing valid names."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; valid variants: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def check_pretrained_config(variant: Variant, model_config: Any, source: str = "") -> None:
    """Raise ``ValueError`` if a pre-trained bundle's ``ModelConfig`` does not fit ``variant``.

    Checks the action source (DRP's a^agg vs action-free) and every DAE ablation switch.
    """
    where = f" ({source})" if source else ""
    problems = []
    if model_config.action_source != variant.action_source:
        problems.append(
            f"action_source is {model_config.action_source!r}, the variant needs "
            f"{variant.action_source!r}"
        )
    if variant.uses_dae:
        for name, want in variant.required_switches().items():
            have = getattr(model_config.dae, name, None)
            if have != want:
                problems.append(f"dae.{name} is {have!r}, the variant needs {want!r}")
    if problems:
        raise ValueError(
            f"pre-trained checkpoint{where} does not match variant {variant.name!r}: "
            + "; ".join(problems)
            + ". Pre-train with the matching switch (drp pretrain --ablation ...)."
        )


def check_observation_space(variant: Variant, space: Any, env_id: str = "") -> None:
    """Raise ``ValueError`` unless ``space`` holds what ``variant`` reads (pixels, atomic)."""
    name = f"environment {env_id!r}" if env_id else "the environment"
    if not isinstance(space, spaces.Dict) or "pixels" not in space.spaces:
        raise ValueError(
            f"{name} must have Dict observations with 'pixels' (DRP envs, e.g. DRP/Reach-v0); "
            f"got {space}"
        )
    if variant.needs_atomic:
        missing = [k for k in ATOMIC_KEYS if k not in space.spaces]
        if missing:
            raise ValueError(
                f"variant {variant.name!r} needs atomic-action observations but {name} lacks "
                f"{missing}; use a DRP/* environment (they emit {list(ATOMIC_KEYS)})"
            )


def check_atomic_shapes(model_config: Any, space: spaces.Dict, env_id: str = "") -> None:
    """Raise ``ValueError`` if the env's K, P or image size differ from the pre-trained DAE's."""
    name = f"environment {env_id!r}" if env_id else "the environment"
    k, p = model_config.dae.num_points, model_config.dae.patch_size
    s = model_config.image.image_size
    flow = space.spaces["atomic_flow"].shape
    pixels = space.spaces["pixels"].shape
    if tuple(flow) != (k, p, p, 2) or tuple(pixels[:2]) != (s, s):
        raise ValueError(
            f"{name} emits atomic_flow {tuple(flow)} and pixels {tuple(pixels)}, the pre-trained "
            f"model expects atomic_flow {(k, p, p, 2)} and pixels {(s, s, 3)}"
        )
