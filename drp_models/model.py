"""DRPModel: the whole pre-trained bundle (DAE + MAE decoder, latent dynamics model, image enc/dec).

Pre-training loss (Algorithm 1): L = mae_weight * L_MAE (Eq. 5) + L_dyn (Eq. 6), where L_dyn's
action is a^agg = the DAE's [MAT] with no masking. ``stages`` picks the terms: the paper trains
"deconstruct" (L_MAE) then "recompose" (L_dyn); both together is joint training. Unless
``ModelConfig.detach_agg`` is set, L_dyn's gradients flow back into the DAE through a^agg.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from drp_models.config import ModelConfig
from drp_models.latent_dynamics import LatentDynamicsModel, sample_frames
from drp_models.mae import MotionMAE

STAGES: tuple[str, ...] = ("deconstruct", "recompose")


class DRPModel(nn.Module):
    """MotionMAE (``self.mae``, its DAE at ``self.mae.encoder``) + ``self.dynamics``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.config = cfg
        self.mae = MotionMAE(cfg.dae)
        self.dynamics = LatentDynamicsModel(cfg)

    def aggregate(self, batch: dict) -> Tensor:
        """a^agg [B, T, dim] of a batch (all valid tokens visible)."""
        return self.mae.aggregate(batch)

    def losses(
        self,
        batch: dict,
        generator: torch.Generator | None = None,
        stages: Sequence[str] = STAGES,
        decode_fraction: float = 1.0,
    ) -> tuple[Tensor, dict[str, float]]:
        """Total pre-training loss of the chosen ``stages`` and its metrics (floats).

        ``batch`` holds pixels, atomic_flow, atomic_coords, atomic_mask and is_first, each with
        [B, T] leading; ``generator`` drives the MAE masking and the choice of the decoded
        frames (``decode_fraction`` of each clip's frames enter the image term of L_dyn).
        """
        stages = tuple(stages)
        bad = [s for s in stages if s not in STAGES]
        if bad or not stages:
            raise ValueError(f"stages must be a non-empty subset of {STAGES}, got {stages}")
        total: Tensor | None = None
        metrics: dict[str, float] = {}
        if "deconstruct" in stages:
            l_mae, m = self.mae.loss(batch, generator)
            total = self.config.mae_weight * l_mae
            metrics.update(m)
        if "recompose" in stages:
            missing = [k for k in ("pixels", "is_first") if k not in batch]
            if missing:
                raise ValueError(f"batch lacks {missing} needed by the recompose stage")
            a_agg = None
            if self.config.action_source == "mat":
                a_agg = self.aggregate(batch)
                if self.config.detach_agg:
                    a_agg = a_agg.detach()
            b, t = batch["pixels"].shape[:2]
            decode = sample_frames(b, t, decode_fraction, generator, batch["pixels"].device)
            l_dyn, m, _ = self.dynamics.loss(batch["pixels"], a_agg, batch["is_first"],
                                             decode=decode)
            total = l_dyn if total is None else total + l_dyn
            metrics.update(m)
        assert total is not None
        metrics["loss"] = total.item()
        return total, metrics
