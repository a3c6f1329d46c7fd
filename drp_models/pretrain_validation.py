"""Validation of a pre-training run on the held-out split of its corpus (``split.json``).

A corpus rendered by ``drp videos`` holds out whole sources (bodies the model never trains on)
and some episodes of every training source (:mod:`drp_models.data.split`). Pre-training then
trains only on the split's training videos, and every ``validate_every`` steps it computes both
losses on a fixed set of windows of three parts:

- ``train``: windows of training videos, the reference at the same settings;
- ``held_out_episodes``: unseen episodes of the trained bodies (memorisation shows here);
- ``held_out_sources``: bodies never trained on (transfer shows here).

Each part's windows are drawn once from the run's seed, so that every validation pass sees the
same frames; the losses are computed without gradients, with the MAE masks and the latent
samples drawn from generators re-seeded for every pass (the run's own random streams are left
as they were), every frame decoded, and both stages (L_MAE, Eq. 5, and
L_dyn, Eq. 6) whatever the schedule's stage. Besides the losses, ``image_error`` is L_dyn's image
term less its Gaussian constant (0.5 x the squared error summed over a frame), the part of the
reconstruction that the model can change.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from drp_models.data.sampler import ClipSampler
    from drp_models.data.split import CorpusSplit

VALIDATION_PARTS = ("train", "held_out_episodes", "held_out_sources")
# The metrics logged per part, as validation/<part>/<metric>.
VALIDATION_METRICS = ("mae_loss", "dyn_loss", "image_nll", "image_error", "kl")


@dataclass(frozen=True)
class ValidationWindows:
    """The fixed windows of one run's validation: per part, ``(video index, start)`` pairs of
    the sampler they are cut from."""

    parts: dict[str, tuple[tuple[int, int], ...]]

    @property
    def empty(self) -> bool:
        """No part holds a window (a corpus without a split, or with nothing held out)."""
        return not any(self.parts.values())


def validation_windows(sampler: ClipSampler, split: CorpusSplit, clips: int,
                       seed: int) -> ValidationWindows:
    """Up to ``clips`` windows of each part, drawn from ``seed``: uniform over the part's videos
    in the sampler's cache, each cut at a uniform start. A part none of whose videos is in the
    cache (or long enough) has no windows."""
    if clips < 1:
        raise ValueError(f"clips must be >= 1, got {clips!r}")
    ids = {video_id: index for index, video_id in enumerate(sampler.ids)}
    members = {"train": split.train, "held_out_episodes": split.held_out_episodes,
               "held_out_sources": split.held_out_sources_videos}
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
    parts = {}
    for part in VALIDATION_PARTS:
        videos = sorted(ids[v] for v in members[part] if v in ids)
        if not videos:
            parts[part] = ()
            continue
        chosen = rng.choice(videos, size=clips)
        parts[part] = tuple(
            (int(v), int(rng.integers(sampler.video_length(v) - sampler.seq_len + 1)))
            for v in chosen)
    return ValidationWindows(parts)


def _batch(sampler: ClipSampler, windows: tuple[tuple[int, int], ...],
           device: torch.device) -> dict[str, torch.Tensor]:
    pieces = [sampler.window(v, start) for v, start in windows]
    return {k: torch.cat([p[k] for p in pieces]).to(device) for k in pieces[0]}


@torch.no_grad()
def validation_losses(model: torch.nn.Module, sampler: ClipSampler, windows: ValidationWindows,
                      batch_size: int, seed: int, device: torch.device,
                      precision: Callable[[], AbstractContextManager]) -> dict[str, float]:
    """``{"validation/<part>/<metric>": mean}`` over each non-empty part's windows (metrics:
    :data:`VALIDATION_METRICS`), the model left in the mode it was in and torch's random
    streams as they were. ``precision`` gives the run's autocast region."""
    was_training = model.training
    model.eval()
    out: dict[str, float] = {}
    try:
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            for part, chosen in windows.parts.items():
                if chosen:
                    torch.manual_seed(seed)  # the same latent samples at every pass
                    masking = torch.Generator(device=device).manual_seed(seed)  # same masks
                    out.update(_part_losses(model, sampler, part, chosen, batch_size, masking,
                                            device, precision))
    finally:
        model.train(was_training)
    return out


def _part_losses(model: torch.nn.Module, sampler: ClipSampler, part: str,
                 chosen: tuple[tuple[int, int], ...], batch_size: int, masking: torch.Generator,
                 device: torch.device, precision: Callable[[], AbstractContextManager]
                 ) -> dict[str, float]:
    sums = dict.fromkeys(VALIDATION_METRICS, 0.0)
    for first in range(0, len(chosen), batch_size):
        piece = chosen[first:first + batch_size]
        batch = _batch(sampler, piece, device)
        with precision():
            _, metrics = model.losses(batch, generator=masking,
                                      stages=("deconstruct", "recompose"))
        constant = 0.5 * math.log(2 * math.pi) * math.prod(batch["pixels"].shape[-3:])
        metrics["image_error"] = metrics["image_nll"] - constant
        for name in VALIDATION_METRICS:
            sums[name] += float(metrics[name]) * len(piece)
    return {f"validation/{part}/{name}": total / len(chosen) for name, total in sums.items()}
