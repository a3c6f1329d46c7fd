"""One rule for a^agg in fine-tuning, shared by the training path and the acting path.

The DAE was pre-trained on clips of T = ``agg_window`` (25) frames with temporal positions
0 .. T-1, each frame reading the frames before it in its clip. In an episode the rule is:

    the a^agg of step t is the [MAT] output at t of the DAE over the *block* of t's own episode
    that holds t, where blocks are consecutive runs of ``agg_window`` steps counted from the
    episode's first step; positions count from the block's first step (0 .. agg_window - 1).

So step t reads at most ``agg_window`` frames, never a frame of another episode, and every
(position, history) pair is one the DAE saw in pre-training. Acting keeps the current block's
tokens (:class:`BlockWindows`: cleared at an episode start and every ``agg_window`` steps);
training reads the replay's ``episode_step`` and ``is_first`` (:func:`episode_blocks`) over a
window that starts up to ``agg_window - 1`` steps before the training sequence (the replay's
``context``), so that the first steps of a sequence see their whole block too. Both give the
same a^agg for the same step (a test holds them to 1e-5).

The MAE fine-tuning loss (Eq. 7) uses pre-training's clip rule on the training sequence itself
(:func:`sequence_blocks`): blocks cut at episode starts and at block boundaries, positions from
each piece's first frame, like clips that start anywhere in a video.
"""

from __future__ import annotations

import torch
from torch import Tensor


def episode_blocks(episode_step: Tensor, is_first: Tensor, window: int) -> tuple[Tensor, Tensor]:
    """(positions, segments), long [B, L], of steps with their index in the episode.

    ``positions`` = episode_step mod window; a new segment starts at every episode start and
    every block boundary (position 0)."""
    positions = episode_step.long() % window
    starts = is_first.bool() | (positions == 0)
    return positions, starts.long().cumsum(1)


def sequence_blocks(episode_step: Tensor, is_first: Tensor, window: int) -> tuple[Tensor, Tensor]:
    """Like :func:`episode_blocks`, but the sequence's first step also starts a segment and
    positions count from each segment's first step within the sequence."""
    starts = is_first.bool() | (episode_step.long() % window == 0)
    starts[:, 0] = True
    index = torch.arange(starts.shape[1], device=starts.device).expand_as(starts)
    first = torch.where(starts, index, torch.zeros_like(index)).cummax(dim=1).values
    return index - first, starts.long().cumsum(1)


def steps_since_first(is_first: Tensor) -> Tensor:
    """long [B, T]: each step's index since the last ``is_first`` (the first row counts as an
    episode start), for batches that carry no ``episode_step``."""
    starts = is_first.bool().clone()
    starts[:, 0] = True
    index = torch.arange(starts.shape[1], device=starts.device).expand_as(starts)
    return index - torch.where(starts, index, torch.zeros_like(index)).cummax(dim=1).values


class BlockWindows:
    """The acting side: per environment, the atomic tokens of the current block.

    ``push(i, tokens, is_first)`` appends one step's tokens (dict of tensors, no batch axis) of
    env ``i``, first clearing the window at an episode start or a block boundary, and returns the
    window as a clip ([1, n, ...] per key) whose last frame is the new step."""

    def __init__(self, num_envs: int, window: int) -> None:
        self.window = int(window)
        self.frames: list[list[dict[str, Tensor]]] = [[] for _ in range(num_envs)]
        self.steps = [0] * num_envs  # episode step of the next frame of each env

    def push(self, i: int, tokens: dict[str, Tensor], is_first: bool) -> dict[str, Tensor]:
        if is_first:
            self.steps[i] = 0
        if self.steps[i] % self.window == 0:
            self.frames[i].clear()
        self.frames[i].append(tokens)
        self.steps[i] += 1
        return {k: torch.stack([f[k] for f in self.frames[i]])[None] for k in tokens}
