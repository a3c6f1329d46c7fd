"""Checks of a fine-tuning run's settings against its environment and its pre-trained model, made
once, when the run is built, before any training; and the explanation of a run that ended
without an update."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.model.config import FinetuneConfig
from agents.model.variants import Variant, check_observation_space, check_pretrained_config
from drp_envs.atomic import TokenSpec


def check_run_arguments(seed: Any, num_envs: Any) -> None:
    """``seed`` a non-negative int and ``num_envs`` a positive int (None: the default), else a
    one-line ValueError naming the argument."""
    for name, value, low in (("seed", seed, 0), ("num_envs", num_envs, 1)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def task_length(env_id: str) -> int | None:
    """The episode length ``env_id`` is registered with (its task's length), None if unknown."""
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return None
    return spec.max_episode_steps


def check_episode_lengths(config: FinetuneConfig, env_id: str) -> None:
    """Refuse ``episode_steps`` / ``eval_episode_steps`` longer than the task's episodes: the
    environment would end them at its own length, silently."""
    limit = task_length(env_id)
    if limit is None:
        return
    for name in ("episode_steps", "eval_episode_steps"):
        value = getattr(config, name)
        if value is not None and value > limit:
            raise ValueError(f"{name}={value} is longer than the episodes of {env_id} ({limit} "
                             f"steps), which end at {limit} whatever is asked; use {name} <= "
                             f"{limit}")


def token_spec_for(config: FinetuneConfig, model: Any) -> TokenSpec | None:
    """The tokens the run's environment must emit: those the model's DAE reads (None without a
    model), at the config's image size, which must be the model's."""
    if model is None:
        return None
    spec = TokenSpec.from_model(model.config)
    if spec.image_size != config.image_size:
        raise ValueError(f"the config's image_size is {config.image_size}, the pre-trained model "
                         f"reads {spec.image_size} x {spec.image_size} frames")
    return spec


def check_env(env: gym.Env, env_id: str, config: FinetuneConfig, variant: Variant,
              model: Any = None, source: str = "") -> None:
    """``ValueError`` unless ``env`` emits what ``variant`` and ``model`` read: a Dict space with
    pixels of the config's size (and the model's atomic-action tokens where the variant reads
    them), a 1-D Box of actions; and unless the model (``source``: where it came from) is one
    the variant can use."""
    space = env.observation_space
    check_observation_space(variant, space, env_id)
    if model is not None:
        info = getattr(model, "pretrained_info", None)
        check_pretrained_config(variant, model.config, source,
                                None if info is None else info.schedule)
        if variant.needs_atomic:
            TokenSpec.from_model(model.config).check_space(space, f"environment {env_id!r}")
    actions = env.action_space
    if not isinstance(actions, gym.spaces.Box) or len(actions.shape) != 1:
        raise ValueError(f"{env_id!r} must have a 1-D Box action space, got {actions}")
    size = config.image_size
    if tuple(space.spaces["pixels"].shape) != (size, size, 3):
        raise ValueError(
            f"{env_id!r} emits pixels {tuple(space.spaces['pixels'].shape)}, the config "
            f"expects ({size}, {size}, 3) (field image_size)"
        )


def no_update_reason(config: FinetuneConfig, env_steps: int, updates: int) -> str | None:
    """Why a run of ``config`` has made no update in ``env_steps`` (None once ``updates`` > 0):
    updates start after the prefill, once one environment holds a whole training sequence in
    the replay."""
    if updates:
        return None
    cfg = config
    return (f"no update was made in {env_steps} env steps: updates start after "
            f"prefill={cfg.prefill} env steps, once an environment holds seq_len={cfg.seq_len} "
            "steps in the replay; train for more steps (or lower prefill / seq_len)")
