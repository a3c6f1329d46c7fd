"""Checks of a fine-tuning run's settings against its environment, made before any training, and
the explanation of a run that ended without an update."""

from __future__ import annotations

from typing import TYPE_CHECKING

import gymnasium as gym

from agents.config import FinetuneConfig

if TYPE_CHECKING:
    from agents.finetuner import Finetuner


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


def no_update_reason(ft: Finetuner) -> str | None:
    """Why a run has made no update yet (None once it has): updates start after the prefill,
    once one environment holds a whole training sequence in the replay."""
    if ft.updates:
        return None
    cfg = ft.config
    return (f"no update was made in {ft.env_steps} env steps: updates start after "
            f"prefill={cfg.prefill} env steps, once an environment holds seq_len={cfg.seq_len} "
            "steps in the replay; train for more steps (or lower prefill / seq_len)")
