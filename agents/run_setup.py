"""Starting a fine-tuning run: a new one for an environment and a variant, or the run a folder
already holds, resumed.

:func:`start_run` is :meth:`agents.finetuner.Finetuner.from_env`. Every check (unknown variant or
device, an environment without the observations the variant reads, pre-trained weights that are
not a DRP bundle or do not fit the variant, episode lengths beyond the task's) raises
``ValueError`` before any training. The pre-trained weights are found and their config read once
(:func:`read_weights`); the checks of the environment and the model against the variant run once,
when the :class:`~agents.finetuner.Finetuner` is built (:mod:`agents.run_checks`).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from agents.config import FinetuneConfig
from agents.persistence import apply_resume_changes, resume_changes
from agents.run_checks import check_episode_lengths, check_run_arguments
from agents.variants import get_variant, weights_to_load
from drp_models.pretrained import PretrainedInfo, load_pretrained, read_pretrained
from drp_models.runtime.checkpoint import latest_checkpoint
from drp_models.runtime.device import default_device, parse_device
from drp_models.runtime.run_lock import RunLock

if TYPE_CHECKING:
    from agents.finetuner import Finetuner


def start_run(
    cls: type[Finetuner],
    env_id: str,
    pretrained: str | Path | PretrainedInfo | None = None,
    variant: str | None = None,
    preset: str | None = None,
    seed: int | None = None,
    logdir: str | Path | None = None,
    num_envs: int | None = None,
    device: torch.device | str | None = None,
    take_over: bool = False,
    **overrides: Any,
) -> Finetuner:
    """``Finetuner.from_env``: a run for ``env_id``; resumed if ``logdir`` holds a checkpoint.

    Every check (unknown variant or device, env without the observations the variant reads,
    a pre-trained folder that is not a DRP checkpoint or does not match the variant, episode
    lengths beyond the task's) raises ``ValueError`` here, before any training.
    ``overrides`` are FinetuneConfig fields (strings are converted). ``variant``,
    ``preset``, ``seed`` and ``num_envs`` default to "drp", "small", 0 and 1 for a new run;
    ``pretrained`` defaults to the weights shipped for the variant.

    A resumed run keeps its stored settings: the arguments given (those left as None are
    not compared) must agree with them, else `agents.persistence.ResumeMismatchError` lists
    the differences; logging/evaluation/checkpoint intervals are applied and recorded.
    ``logdir`` is held by the returned run until ``Finetuner.close`` (or until the run is
    garbage-collected): another process, or another live run of this process, on the same
    folder is refused with `drp_models.runtime.run_lock.RunLockedError`; ``take_over=True``
    takes the folder from a live run of this process instead (that run can no longer write
    there). A folder that this call made and left empty is removed when it fails.
    """
    v = get_variant("drp" if variant is None else variant)
    check_run_arguments(seed, num_envs)
    config = FinetuneConfig.for_env(env_id, preset or "small", **overrides)
    device = parse_device(device)
    lock = (RunLock(logdir, owner=f"a fine-tuning run of {env_id}", take_over=take_over)
            if logdir is not None else None)
    try:
        if logdir is not None and latest_checkpoint(logdir) is not None:
            lock.release()  # Finetuner.load takes the folder itself, for the run it returns
            ft = cls.load(logdir, device=device)
            try:
                if ft.env_id != env_id or variant is not None and ft.variant.name != v.name:
                    raise ValueError(
                        f"{logdir} holds a run of {ft.env_id!r} / variant "
                        f"{ft.variant.name!r}, not {env_id!r} / {v.name!r}: use another "
                        "logdir"
                    )
                apply_resume_changes(ft, resume_changes(ft, pretrained, preset, seed,
                                                        num_envs, overrides))
            except BaseException:
                ft.close()
                raise
            return ft
        check_episode_lengths(config, env_id)
        model, source = None, None
        if v.pretrained:
            info = read_weights(weights_to_load(v, pretrained))
            model, source = load_weights(info, device), info.source
        elif v.random_init:  # no-pre: the DRP stack of the model preset, random weights
            from drp_models.config import get_preset, preset_names
            from drp_models.model import DRPModel

            torch.manual_seed(0 if seed is None else seed)
            model = DRPModel(get_preset(preset if preset in preset_names() else "small"))
            if pretrained is not None:
                warnings.warn(f"variant {v.name!r} starts from random weights; ignoring "
                              f"{pretrained}", stacklevel=3)
        elif pretrained is not None:
            warnings.warn(f"variant {v.name!r} uses no pre-trained model; ignoring "
                          f"{pretrained}", stacklevel=3)
        ft = cls(env_id, config, v, model, seed=0 if seed is None else seed, logdir=logdir,
                 num_envs=1 if num_envs is None else num_envs, device=device,
                 pretrained_source=source)
    except BaseException:
        if lock is not None:
            lock.release()
        raise
    ft._run_lock, ft.resume_changes = lock, []
    return ft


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


