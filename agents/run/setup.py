"""The parts of a new fine-tuning run: its variant and config checked, its pre-trained model
found, read once and loaded (or built with random weights, or none).

:meth:`agents.run.finetuner.Finetuner.from_env` starts a run from these parts, or resumes the
run a folder holds. Every check (unknown variant or device, pre-trained weights that are not a
DRP bundle or do not fit the variant, episode lengths beyond the task's) raises ``ValueError``
before any training; the checks of the environment and the model against the variant run once,
when the run is built (:mod:`agents.run.checks`).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from agents.model.config import FinetuneConfig
from agents.model.variants import Variant, weights_to_load
from agents.run.checks import check_episode_lengths
from drp_models.pretrained import PretrainedInfo, load_pretrained, read_pretrained
from drp_models.runtime.device import default_device


def new_run_model(variant: Variant, config: FinetuneConfig, env_id: str,
                  pretrained: str | Path | PretrainedInfo | None, preset: str | None,
                  seed: int | None, device: torch.device) -> tuple[torch.nn.Module | None,
                                                                   str | None]:
    """The pre-trained model of a new run of ``variant`` on ``env_id`` and where it came from:
    the weights ``pretrained`` names (default: those shipped for the variant), the DRP stack of
    the model preset with random weights (``no-pre``), or none. Raises ``ValueError`` for
    episode lengths beyond the task's and for weights that are not a usable DRP bundle."""
    check_episode_lengths(config, env_id)
    if variant.pretrained:
        info = read_weights(weights_to_load(variant, pretrained))
        return load_weights(info, device), info.source
    if variant.random_init:  # no-pre: the DRP stack of the model preset, random weights
        from drp_models.config import get_preset, preset_names
        from drp_models.model import DRPModel

        torch.manual_seed(0 if seed is None else seed)
        model = DRPModel(get_preset(preset if preset in preset_names() else "small"))
        if pretrained is not None:
            warnings.warn(f"variant {variant.name!r} starts from random weights; ignoring "
                          f"{pretrained}", stacklevel=3)
        return model, None
    if pretrained is not None:
        warnings.warn(f"variant {variant.name!r} uses no pre-trained model; ignoring "
                      f"{pretrained}", stacklevel=3)
    return None, None


def read_weights(pretrained: str | Path | PretrainedInfo) -> PretrainedInfo:
    """The config of pre-trained weights (read once), with a clear error when ``pretrained`` is
    not a DRP pre-trained folder or name."""
    try:
        return read_pretrained(pretrained)
    except (FileNotFoundError, TypeError, KeyError) as err:
        raise ValueError(f"{pretrained} is not a DRP pre-trained checkpoint: {err}") from err
    except ValueError as err:
        raise ValueError(f"{pretrained} is not a usable DRP pre-trained checkpoint: {err}"
                         ) from err


def load_weights(info: PretrainedInfo, device: torch.device | str | None = None
                 ) -> torch.nn.Module:
    """The DRP bundle of ``info`` on ``device`` (its ``pretrained_info`` set)."""
    try:
        return load_pretrained(info, component="all", device=device or default_device())
    except (FileNotFoundError, OSError, RuntimeError) as err:
        raise ValueError(f"{info.source} is not a DRP pre-trained checkpoint: {err}") from err
