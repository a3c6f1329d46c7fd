"""Collection for fine-tuning: the training environments stepped together (Algorithm 2 lines 7-9).

A :class:`Driver` owns the vector environment of a run and everything about stepping it:

- ``num_envs`` environments, ``gymnasium.make_vec`` (``"async"`` with the ``"spawn"`` start
  method when there are several: MuJoCo's EGL contexts hang in a forked child, so a script that
  trains with ``num_envs > 1`` needs the usual ``if __name__ == "__main__":`` guard);
- next-step autoreset: after an episode ends the following vector step returns the reset
  observation; its action is ignored and it is not an env step, but it is stored (``is_first``);
- the replay writes: step t of an env stores o_t, the action a_{t-1} that led to it and the
  reward received on arriving at it (zeros at a reset);
- episode statistics: return and (Meta-World) success of every finished episode;
- the prefill hand-off: during the prefill every env acts at random; the filter (line 7) starts
  when the prefill ends, and each env keeps acting at random until its next episode starts, from
  which step on it acts with the actor, so that the filter never starts in the middle of an
  episode.

The actor is any :class:`agents.run.policy.BatchActor` (the run's
:class:`agents.run.finetuner.Finetuner`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.run.policy import BatchActor
from agents.run.replay import ReplayBuffer


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None,
             max_episode_steps: int | None = None) -> gym.Env:
    """``gym.make`` with clear errors for an unknown id or an unsupported keyword argument."""
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise ValueError(f"cannot make environment {env_id!r}: {err}") from err
    except TypeError as err:
        raise ValueError(
            f"environment {env_id!r} does not accept keyword arguments {sorted(kwargs)}: {err}"
        ) from err


class Driver:
    """The training environments of a run, their replay writes and episode statistics.

    Args:
        env_id: the Gymnasium id.
        num_envs: environments stepped together.
        env_kwargs: ``gym.make`` keyword arguments (the atomic-action settings of the model).
        episode_steps: episode length of the training envs (None: the env's own).
        replay: where every step goes.
        actor: acts once the prefill is over.
        rng: draws the random actions (the run's generator, saved with its checkpoints).
        seed: the seed of the first reset.
    """

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict[str, Any],
                 episode_steps: int | None, replay: ReplayBuffer, actor: BatchActor,
                 rng: np.random.Generator, seed: int) -> None:
        kwargs = dict(env_kwargs)
        if episode_steps is not None:
            kwargs["max_episode_steps"] = episode_steps
        if num_envs > 1:  # spawn: MuJoCo's GL contexts do not survive a fork
            self.venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="async",
                                     vector_kwargs={"context": "spawn"}, **kwargs)
        else:
            self.venv = gym.make_vec(env_id, num_envs=1, vectorization_mode="sync", **kwargs)
        self.num_envs, self.replay, self.actor, self.rng = num_envs, replay, actor, rng
        space = self.venv.single_action_space
        self.low, self.high = space.low, space.high
        self.action_dim = int(space.shape[0])
        self.obs, _ = self.venv.reset(seed=seed)
        self.done = np.zeros(num_envs, bool)  # the last step ended the env's episode
        self.episode_return = np.zeros(num_envs)
        self.episode_success = np.zeros(num_envs, bool)
        self.on_policy = np.zeros(num_envs, bool)  # the env acts with the actor
        self.state = actor.initial_state(num_envs)
        zeros = np.zeros(self.action_dim, np.float32)
        for i in range(num_envs):
            replay.add(_index(self.obs, i), zeros, 0.0, True, False, env_index=i)

    def actions(self, acting: bool) -> np.ndarray:
        """Each env's next action: uniform at random, or (``acting``: the prefill is over) the
        actor's sample where the env has started an episode since (lines 7-8)."""
        action = self.rng.uniform(self.low, self.high, (self.num_envs, self.action_dim))
        action = action.astype(np.float32)
        if acting:
            self.on_policy |= self.state.is_first.numpy()
            policy = self.actor.act(self.state, self.obs, sample=True)
            action = np.where(self.on_policy[:, None], policy, action).astype(np.float32)
        return action

    def step(self, action: np.ndarray) -> tuple[int, list[dict[str, float]]]:
        """Step every env and store o_t, a_{t-1}, r_t (line 9). Returns the env steps taken (a
        reset step takes none) and the statistics of the episodes that ended."""
        obs, reward, terminated, truncated, info = self.venv.step(action)
        first = self.done.copy()
        zeros = np.zeros(self.action_dim, np.float32)
        for i in range(self.num_envs):
            if first[i]:
                self.replay.add(_index(obs, i), zeros, 0.0, True, False, env_index=i)
                continue
            self.replay.add(_index(obs, i), action[i], float(reward[i]), False,
                            bool(terminated[i]), env_index=i)
            self.episode_return[i] += float(reward[i])
            if "success" in info and info.get("_success", np.ones(self.num_envs, bool))[i]:
                self.episode_success[i] |= float(info["success"][i]) >= 1.0
        done = np.logical_and(np.logical_or(terminated, truncated), ~first)
        episodes = []
        for i in np.flatnonzero(done):
            stats = {"train/return": float(self.episode_return[i])}
            if "success" in info:
                stats["train/success"] = float(self.episode_success[i])
            episodes.append(stats)
            self.episode_return[i], self.episode_success[i] = 0.0, False
        self.done = done
        # a reset observation starts an episode: no previous action, a fresh filter state
        self.state.prev_action = torch.as_tensor(
            np.where(first[:, None], 0.0, action).astype(np.float32))
        self.state.is_first = torch.as_tensor(first)
        self.obs = obs
        return int((~first).sum()), episodes

    def close(self) -> None:
        """Close the environments."""
        self.venv.close()


def _index(obs: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: v[i] for k, v in obs.items()}
