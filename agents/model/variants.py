"""The fine-tuning variants: DRP itself, its baselines and the paper's ablations, one flag each.

A :class:`Variant` says what the fine-tuning stack is built from: which pre-trained bundle (if
any) and which of its config switches it must have, which parts keep their pre-trained weights,
which projection bridges it to the ASDM, which losses train what, and what the environment must
emit (the atomic-action tokens of the pre-trained model's :class:`drp_envs.atomic.TokenSpec`:
``global-flow`` thus gets an environment in global mode). :func:`check_pretrained_config` and
:func:`check_observation_space` run when a :class:`~agents.run.finetuner.Finetuner` is built and
raise ``ValueError`` naming what does not match. docs/variants.md says what each one removes
and why.

=================  ====================  ========================================================
name               paper                 what is built
=================  ====================  ========================================================
``drp`` (default)  DRP                   pre-trained DAE + latent dynamics model, Adapter
``scratch``        DreamerV2             no pre-training: the ASDM reads its own ConvEncoder
``no-pre``         DRP w/o pre.          the DRP stack, DAE and latent dynamics model randomly
                                         initialised (trained at the world-model rate)
``apv``            APV                   action-free pre-trained latent model (no DAE), fine-tuned
                                         as APV: its posterior is the ASDM's input, its decoder
                                         is the ASDM's, L_action trains its encoder and RSSM
``ipv``            IPV                   APV with IPV's context: pre-trained with a context
                                         decoder, which the ASDM decodes with
``no-dyn``         DRP w/o dyn.          DAE pre-trained with L_MAE only; latent dynamics model
                                         initialised afresh
``no-coord-emb``   DRP w/o Coord. Emb.   DAE pre-trained without coordinate embedding
``no-temp-emb``    DRP w/o Temp. Emb.    DAE pre-trained without temporal embedding
``no-intra``       w/o Intra-Atten       DAE pre-trained without intra-frame attention
``no-inter``       w/o Inter-Atten       DAE pre-trained without inter-frame attention
``global-flow``    Global Flow           one whole-frame flow token; env in global mode
``mlp-adapter``    DRP MLP Projection    the Adapter replaced by an MLP projection
=================  ====================  ========================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gymnasium import spaces

from drp_envs.atomic import ATOMIC_KEYS
from drp_models.config import ABLATIONS, DAE_SWITCHES


@dataclass(frozen=True)
class Variant:
    """One baseline or ablation of the fine-tuning stage.

    Attributes:
        name: the id used on the command line.
        description: one line for ``--help`` and error messages.
        pretrained: a pre-trained DRP bundle is loaded (``weights`` unless another is given).
        random_init: the DRP stack is built from the model preset with random weights instead
            (``no-pre``); no weights are loaded.
        action_source: the ``ModelConfig.action_source`` the bundle must have ("mat" or "none").
        context: the bundle must (True) or must not (False) have IPV's context decoder.
        schedule: the pre-training schedule the bundle must come from (None: any); ``no-dyn``
            needs "deconstruct" (L_MAE only).
        dae_switches: DAEConfig switches the bundle must have (the rest at the DRP values).
        reinit_dynamics: re-initialise the latent dynamics model (and its image enc/dec).
        adapter: "adapter" (Section 11.2), "mlp" (MLP projection) or "identity" (APV / IPV: the
            pre-trained feature is the ASDM's observation input as is).
        decoder: "fresh" (the ASDM's context decoder is new, Algorithm 2 line 2) or "pretrained"
            (APV / IPV load the pre-trained decoder, and context encoder, as the ASDM's).
        dyn_loss: L_dyn^ft (Eq. 8) is optimised; APV / IPV set the action-free KL scale to 0
            and their decoder reads the ASDM, so they have none.
        z_grad: overrides ``FinetuneConfig.z_grad`` (APV / IPV: "stack", as published).
        freeze_stack_in_warmup: on Meta-World the pre-trained encoder and RSSM are not stepped
            during the warm-up updates (APV / IPV's ``enc_lr_type: no_pretrain``).
        needs_atomic: the environment must emit atomic-action observations.
        weights: the shipped pre-trained weights made for this variant (a name for
            ``drp_models.load_pretrained``), used when no other weights are given.
    """

    name: str
    description: str
    pretrained: bool = True
    random_init: bool = False
    action_source: str = "mat"
    context: bool = False
    schedule: str | None = None
    dae_switches: dict[str, bool] = field(default_factory=dict)
    reinit_dynamics: bool = False
    adapter: str = "adapter"
    decoder: str = "fresh"
    dyn_loss: bool = True
    z_grad: str | None = None
    freeze_stack_in_warmup: bool = False
    needs_atomic: bool = True
    weights: str | None = "drp-small-sim"

    @property
    def has_stack(self) -> bool:
        """Whether a latent dynamics model (pre-trained or random) sits under the ASDM."""
        return self.pretrained or self.random_init

    @property
    def uses_dae(self) -> bool:
        """Whether the DAE takes part (its a^agg drives the latent dynamics)."""
        return self.has_stack and self.action_source == "mat"

    def required_switches(self) -> dict[str, bool]:
        """Every DAE switch and the value the pre-trained bundle must have for this variant."""
        return {**DAE_SWITCHES, **self.dae_switches}


_ACTION_FREE = {"action_source": "none", "adapter": "identity", "decoder": "pretrained",
                "dyn_loss": False, "z_grad": "stack", "freeze_stack_in_warmup": True,
                "needs_atomic": False}


def _dae_switches(ablation: str) -> dict[str, bool]:
    """The DAE switches of one of the model's ablations (drp_models.config.ABLATIONS)."""
    return {key.removeprefix("dae."): value for key, value in ABLATIONS[ablation].items()}


def _dae_ablation(name: str, label: str) -> Variant:
    return Variant(name, f"{label}: DAE pre-trained without it", dae_switches=_dae_switches(name),
                   weights=f"drp-small-sim-{name}")


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("drp", "DRP: pre-trained DAE + latent dynamics model, Adapter"),
        Variant("scratch", "DreamerV2 from scratch: no pre-training, the ASDM reads a fresh "
                "ConvEncoder", pretrained=False, action_source="none", adapter="identity",
                needs_atomic=False, weights=None),
        Variant("no-pre", "DRP w/o pre.: the DRP stack with a randomly initialised DAE and "
                "latent dynamics model", pretrained=False, random_init=True, weights=None),
        Variant("apv", "APV: action-free pre-trained latent model (no DAE), fine-tuned as APV",
                weights="apv-small-sim", **_ACTION_FREE),
        Variant("ipv", "IPV: APV with the context decoder of IPV's pre-training", context=True,
                weights="ipv-small-sim", **_ACTION_FREE),
        Variant("no-dyn", "DRP w/o dyn.: DAE pre-trained with L_MAE only, latent dynamics "
                "model initialised afresh", schedule="deconstruct", reinit_dynamics=True,
                weights="drp-small-sim-mae"),
        _dae_ablation("no-coord-emb", "DRP w/o Coord. Emb."),
        _dae_ablation("no-temp-emb", "DRP w/o Temp. Emb."),
        _dae_ablation("no-intra", "w/o Intra-Atten"),
        _dae_ablation("no-inter", "w/o Inter-Atten"),
        Variant("global-flow", "Global Flow: one whole-frame flow token per frame",
                dae_switches=_dae_switches("global-flow"), weights="drp-small-sim-global-flow"),
        Variant("mlp-adapter", "DRP MLP Projection: the Adapter replaced by an MLP projection",
                adapter="mlp"),
    )
}


def get_variant(name: str) -> Variant:
    """The variant called ``name``; an unknown name raises ``ValueError`` listing valid names."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; valid variants: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def weights_to_load(variant: Variant, given: Any = None, shipped: bool = True) -> Any:
    """The pre-trained weights ``variant`` starts from: ``given`` (a name, a path or what
    ``drp_models.read_pretrained`` returned), else, with ``shipped``, the weights shipped for
    it; None for a variant without pre-training. ``ValueError`` when it needs weights and has
    none."""
    if not variant.pretrained:
        return None
    choice = given if given is not None else (variant.weights if shipped else None)
    if choice is None:
        raise ValueError(
            f"variant {variant.name!r} needs a pre-trained DRP model (--pretrained PATH, or "
            "pretrained=PATH: a folder written by drp pretrain, or a shipped name); variant "
            "'scratch' trains without one"
        )
    return choice


def check_pretrained_config(variant: Variant, model_config: Any, source: str = "",
                            schedule: str | None = None) -> None:
    """Raise ``ValueError`` if a pre-trained bundle's ``ModelConfig`` does not fit ``variant``.

    Checks the action source (DRP's a^agg vs action-free), the context decoder, every DAE
    ablation switch, and (``schedule``: the bundle's pre-training schedule, when known) the
    schedule the variant needs.
    """
    where = f" ({source})" if source else ""
    problems = []
    if model_config.action_source != variant.action_source:
        problems.append(
            f"action_source is {model_config.action_source!r}, the variant needs "
            f"{variant.action_source!r}"
        )
    if bool(getattr(model_config, "context", False)) != variant.context:
        problems.append(f"context is {getattr(model_config, 'context', False)!r}, the variant "
                        f"needs {variant.context!r}")
    if variant.uses_dae:
        for name, want in variant.required_switches().items():
            have = getattr(model_config.dae, name, None)
            if have != want:
                problems.append(f"dae.{name} is {have!r}, the variant needs {want!r}")
    if variant.schedule is not None and schedule is not None and schedule != variant.schedule:
        problems.append(f"it was pre-trained with schedule {schedule!r}, the variant needs "
                        f"{variant.schedule!r}")
    if problems:
        raise ValueError(
            f"pre-trained checkpoint{where} does not match variant {variant.name!r}: "
            + "; ".join(problems)
            + ". Pre-train with the matching switch (drp pretrain --ablation ... / --schedule)."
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
