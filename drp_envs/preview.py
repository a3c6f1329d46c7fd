"""Pictures of a DRP environment a person can look at: randomized first frames and an episode.

::

    from drp_envs.preview import write_preview
    paths = write_preview("DRP/WalkerRun-v0", "runs/preview")
    # runs/preview/first_frames.png: the first frame of 16 successive resets, in a grid
    # runs/preview/episode.mp4: an episode under random actions, tracked points and flow drawn

Or from the command line: ``drp preview --env DRP/WalkerRun-v0 --out runs/preview``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import gymnasium as gym
import numpy as np
from tqdm import tqdm

from drp_envs.atomic import ATOMIC_KEYS, FRAME_KEYS, draw_keypoints
from drp_envs.registration import ENV_IDS


class PreviewPaths(NamedTuple):
    """The files :func:`write_preview` wrote."""

    first_frames: Path
    episode: Path


def _upscale_factor(size: int, target: int = 256) -> int:
    return max(1, target // size)


def frame_grid(frames: list[np.ndarray], scale: int = 1, border: int = 2) -> np.ndarray:
    """Tile uint8 [H, W, 3] frames into a near-square grid (white borders), upscaled by ``scale``.

    Raises ValueError for an empty list or frames of different shapes.
    """
    if not frames:
        raise ValueError("frame_grid needs at least one frame")
    shape = frames[0].shape
    if any(f.shape != shape or f.dtype != np.uint8 for f in frames) or len(shape) != 3:
        raise ValueError(f"frames must all be uint8 [H, W, 3] of one shape, first is {shape}")
    h, w = shape[0] * scale, shape[1] * scale
    cols = math.ceil(math.sqrt(len(frames)))
    rows = math.ceil(len(frames) / cols)
    grid = np.full(
        (rows * (h + border) + border, cols * (w + border) + border, 3), 255, dtype=np.uint8
    )
    for i, frame in enumerate(frames):
        r, c = divmod(i, cols)
        y, x = border + r * (h + border), border + c * (w + border)
        grid[y : y + h, x : x + w] = cv2.resize(frame, (w, h), interpolation=cv2.INTER_NEAREST)
    return grid


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def _write_mp4(path: Path, pictures: list[np.ndarray], fps: float) -> None:
    h, w = pictures[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV could not open an mp4v writer for {path}")
    try:
        for picture in pictures:
            writer.write(cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    if not path.exists() or path.stat().st_size == 0:
        raise OSError(f"OpenCV wrote no video to {path}")


def write_preview(
    env_id: str,
    out_dir: str | Path,
    num_resets: int = 16,
    episode_steps: int = 100,
    seed: int = 0,
    *,
    progress: bool = True,
    **make_kwargs: Any,
) -> PreviewPaths:
    """Write ``first_frames.png`` and ``episode.mp4`` for ``env_id`` into ``out_dir``.

    Args:
        env_id: a Gymnasium id (e.g. ``"DRP/DrawerOpen-v0"``).
        out_dir: folder to write into (created if missing).
        num_resets: first frames in the grid; reset 0 uses ``seed``, the next ones continue the
            env's seeded sequence (each reset randomizes the scene anew).
        episode_steps: length of the random-action episode (it stops early if the env ends).
        seed: seed of the resets and of the random actions.
        progress: show tqdm progress bars.
        **make_kwargs: passed to ``gymnasium.make`` (e.g. ``image_size=96``, ``num_points=8``).

    Raises:
        ValueError: ``env_id`` is not an environment with DRP observations, or ``out_dir`` is
            a file.

    Returns:
        The two paths. The video shows frame o_{t-1} with each valid keypoint as a dot and its
        flow into o_t as an arrow, upscaled; its frame rate is the env's (at most 30 fps).
    """
    if num_resets < 1:
        raise ValueError(f"num_resets must be >= 1, got {num_resets}")
    if episode_steps < 1:
        raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is an existing file, not a folder")
    env = gym.make(env_id, **make_kwargs)
    try:
        space = env.observation_space
        keys = set(space.spaces) if isinstance(space, gym.spaces.Dict) else set()
        if not set(FRAME_KEYS) <= keys:
            raise ValueError(
                f"{env_id} is not a DRP environment (its observations hold no pixels and "
                f"atomic-action tokens); DRP ids: {', '.join(ENV_IDS)}"
            )
        out.mkdir(parents=True, exist_ok=True)
        firsts = []
        for i in tqdm(range(num_resets), desc="resets", disable=not progress):
            obs, _ = env.reset(seed=seed if i == 0 else None)
            firsts.append(obs["pixels"])
        scale = _upscale_factor(firsts[0].shape[0])
        png = out / "first_frames.png"
        _write_png(png, frame_grid(firsts, scale=scale))

        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        prev = obs["pixels"]
        pictures = [draw_keypoints(prev, {k: obs[k] for k in ATOMIC_KEYS}, scale=scale)]
        for _ in tqdm(range(episode_steps), desc="episode", disable=not progress):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            pictures.append(draw_keypoints(prev, {k: obs[k] for k in ATOMIC_KEYS}, scale=scale))
            prev = obs["pixels"]
            if terminated or truncated:
                break
        fps = min(30.0, float(env.metadata.get("render_fps") or 30.0))
        mp4 = out / "episode.mp4"
        _write_mp4(mp4, pictures, fps)
    finally:
        env.close()
    return PreviewPaths(png, mp4)
