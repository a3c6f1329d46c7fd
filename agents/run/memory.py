"""How much memory a fine-tuning update needs, and a check before a run starts.

The peak of an update is the parameters with their gradients and Adam moments, plus the
activations autograd keeps for the backward pass, which grow linearly with the batch and the
sequence length. The activations are measured, not guessed: one forward pass of the world-model
losses and of the behaviour losses on a single short zero-filled sequence, with every tensor
autograd saves tallied (``torch.autograd.graph.saved_tensors_hooks``, each storage counted
once), then scaled to the batch and the sequence length. :func:`check_update_memory` compares
the estimate with the memory the device has free and refuses a run that cannot fit, naming the
settings that shrink it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from agents.model.behavior import ActorCritic
from agents.model.world_model import WorldModel

# Temporaries (the backward pass's own buffers, allocator slack) on top of what is saved.
_OVERHEAD = 1.3
_PROBE_STEPS = 8  # steps of the probe sequence (and of its a^agg context at most)


@dataclass
class MemoryEstimate:
    """Bytes of one update: ``params`` (weights + grads + Adam moments) and ``activations``."""

    params: int
    activations: int

    @property
    def total(self) -> int:
        return int(self.params + _OVERHEAD * self.activations)


def _zero_batch(observation_space: gym.spaces.Dict, action_dim: int, steps: int
                ) -> dict[str, np.ndarray]:
    batch = {}
    for key, space in observation_space.spaces.items():
        batch[key] = np.zeros((1, steps, *space.shape), space.dtype)
    batch["action"] = np.zeros((1, steps, action_dim), np.float32)
    batch["reward"] = np.zeros((1, steps), np.float32)
    first = np.zeros((1, steps), bool)
    first[:, 0] = True
    batch["is_first"], batch["is_terminal"] = first, np.zeros((1, steps), bool)
    batch["episode_step"] = np.arange(steps, dtype=np.int32)[None]
    return batch


def estimate_update_memory(world_model: WorldModel, behavior: ActorCritic,
                           observation_space: gym.spaces.Dict) -> MemoryEstimate:
    """Measure the activations of one sequence of ``observation_space`` observations through
    ``world_model`` and ``behavior`` and scale them to their config's batch."""
    cfg = world_model.config
    modules = (world_model, behavior)
    n_params = sum(p.numel() * p.element_size() for m in modules for p in m.parameters())
    seen: set[tuple[int, int]] = set()
    saved = 0

    def pack(t: torch.Tensor) -> torch.Tensor:
        nonlocal saved
        storage = t.untyped_storage()
        key = (storage.data_ptr(), storage.nbytes())
        if key not in seen:
            seen.add(key)
            saved += storage.nbytes()
        return t

    full_context = world_model.context
    context, length = min(full_context, _PROBE_STEPS), min(cfg.seq_len, _PROBE_STEPS)
    batch = _zero_batch(observation_space, world_model.action_dim, context + length)
    intrinsic = world_model.intrinsic
    world_model.intrinsic = None  # the probe must not touch the bonus's queue
    generator = world_model.generator.get_state()
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            _, _, post = world_model.losses(batch, context)
            behavior.losses(world_model, post.detach().reshape_lead(-1))
    finally:
        world_model.intrinsic = intrinsic
        world_model.generator.set_state(generator)
    scale = cfg.batch_size * (full_context + cfg.seq_len) / (context + length)
    return MemoryEstimate(params=4 * n_params, activations=int(saved * scale))


def available_memory(device: torch.device) -> int | None:
    """Bytes free for this process on ``device``: free GPU memory, or the system's available
    memory (Linux ``MemAvailable``); None when unknown."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class UpdateMemoryError(ValueError):
    """A fine-tuning update would not fit in the device's free memory."""


def check_update_memory(world_model: WorldModel, behavior: ActorCritic,
                        observation_space: gym.spaces.Dict) -> MemoryEstimate:
    """Raise `UpdateMemoryError` with the estimate (`estimate_update_memory`) and what to change
    when an update cannot fit in the free memory of the world model's device."""
    estimate = estimate_update_memory(world_model, behavior, observation_space)
    device = world_model.device
    free = available_memory(device)
    if free is not None and estimate.total > free:
        cfg = world_model.config
        per_seq = _OVERHEAD * estimate.activations / cfg.batch_size
        fits = max(0, int((free - estimate.params) / per_seq))
        raise UpdateMemoryError(
            f"a fine-tuning update needs about {estimate.total / 2**30:.1f} GiB on "
            f"{device.type} (batch {cfg.batch_size} x {cfg.seq_len}: "
            f"{estimate.activations / 2**30:.1f} GiB of activations, "
            f"{estimate.params / 2**30:.2f} GiB of parameters and optimizer state) but "
            f"{free / 2**30:.1f} GiB are free: set batch_size={fits} or less (--set "
            f"batch_size=...), or shorten seq_len, or use the small preset; memory_check=false "
            f"skips this check")
    return estimate
