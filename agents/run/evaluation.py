"""Evaluation episodes and their score, a random policy, and evaluation videos.

Score (docs/paper.md): Meta-World = success rate, an episode succeeds if ANY of its steps has
``info["success"] == 1`` (success does not end the episode); DMCR = mean episode return. For an
environment that is neither, the score is the success rate when its infos carry ``"success"``,
else the mean return.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from drp_envs.output_paths import file_problem
from drp_models.data.video_io import open_video_writer
from drp_models.runtime.atomic_write import atomic_path

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")  # containers that take write_video's mp4v


def random_policy(action_space: gym.spaces.Box, seed: int = 0) -> Callable[[Any], np.ndarray]:
    """A policy drawing uniform actions from ``action_space`` (seeded); has ``.reset()``."""
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"random_policy needs a Box action space, got {action_space}")
    rng = np.random.default_rng(seed)
    low, high = action_space.low, action_space.high

    class _Random:
        def __call__(self, obs: Any) -> np.ndarray:
            return rng.uniform(low, high).astype(action_space.dtype)

        def reset(self) -> None:
            pass

    return _Random()


def _benchmark(env: gym.Env) -> str | None:
    spec = getattr(env, "spec", None)
    if spec is None or spec.id is None:
        return None
    from agents.model.config import benchmark_of

    return benchmark_of(spec.id)


def check_video_path(path: str | Path, option: str = "video") -> Path:
    """``path`` if `write_video` can write it, else a one-line ValueError naming it (after
    ``option``): a folder, a path under a file, or a name without a video suffix
    (:data:`VIDEO_SUFFIXES`)."""
    path = Path(path)
    problem = file_problem(path, "eval.mp4")
    if problem is None and path.suffix.lower() not in VIDEO_SUFFIXES:
        problem = (f"{path} has no video suffix ({', '.join(VIDEO_SUFFIXES)}); e.g. "
                   f"{path.with_suffix('.mp4')}")
    if problem is not None:
        raise ValueError(f"{option} {problem}")
    return path


def write_video(frames: list[np.ndarray], path: str | Path, fps: int = 20, scale: int = 4) -> Path:
    """Write uint8 RGB frames [H, W, 3] to an mp4 (mp4v), upscaled ``scale`` x (nearest
    neighbour), one frame at a time.

    Written atomically (``atomic_path``): a full disk or a folder that cannot be written is a
    one-line ``FileWriteError`` and leaves no temporary file."""
    import cv2

    if not frames:
        raise ValueError("write_video needs at least one frame")
    path = Path(path)
    first = np.asarray(frames[0])
    height, width = first.shape[0] * scale, first.shape[1] * scale
    with atomic_path(path) as tmp:
        writer = open_video_writer(tmp, "mp4v", fps, (width, height), name=path.name)
        try:
            for frame in frames:
                big = cv2.resize(np.asarray(frame, np.uint8), (width, height),
                                 interpolation=cv2.INTER_NEAREST)
                writer.write(cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
    return path


def run_episodes(
    env_id_or_env: str | gym.Env,
    policy: Callable[[Any], np.ndarray],
    episodes: int = 10,
    seed: int = 0,
    video_path: str | Path | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` full episodes with ``policy`` and score them.

    Args:
        env_id_or_env: a registered id (made here, closed at the end) or an env instance.
        policy: callable(obs) -> action; its ``reset()`` (if any) is called at each episode start.
        episodes: number of episodes (>= 1).
        seed: the first episode resets with ``seed``, the next with ``seed + 1``, ...
        video_path: where to write an mp4 of the first episode (frames upscaled 4x), or None.
        env_kwargs: extra ``gym.make`` keyword arguments when an id is given.

    Returns:
        {"score", "returns", "success_rate" (None when the env reports no success), "episodes",
        "lengths"}.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    if video_path is not None:  # before the first episode, not after the last
        check_video_path(video_path)
    own = isinstance(env_id_or_env, str)
    env = gym.make(env_id_or_env, **(env_kwargs or {})) if own else env_id_or_env
    returns, lengths, successes = [], [], []
    saw_success = False
    frames: list[np.ndarray] = []
    try:
        for ep in range(episodes):
            if hasattr(policy, "reset"):
                policy.reset()
            obs, info = env.reset(seed=seed + ep)
            total, steps, success = 0.0, 0, False
            record = video_path is not None and ep == 0
            if record:
                frames.append(_frame(obs, env))
            done = False
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy(obs))
                total += float(reward)
                steps += 1
                if "success" in info:
                    saw_success = True
                    success = success or float(info["success"]) >= 1.0
                if record:
                    frames.append(_frame(obs, env))
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
            successes.append(success)
    finally:
        if own:
            env.close()
    if video_path is not None and frames:
        write_video(frames, video_path)
    success_rate = float(np.mean(successes)) if saw_success else None
    bench = _benchmark(env)
    use_success = success_rate is not None and bench != "dmcr"
    score = success_rate if use_success else float(np.mean(returns))
    return {"score": float(score), "returns": returns, "success_rate": success_rate,
            "episodes": episodes, "lengths": lengths}


def _frame(obs: Any, env: gym.Env) -> np.ndarray:
    if isinstance(obs, dict) and "pixels" in obs:
        return np.asarray(obs["pixels"], np.uint8)
    frame = env.render()
    if frame is None:
        raise ValueError("video needs 'pixels' observations or an env with render_mode='rgb_array'")
    return np.asarray(frame, np.uint8)
