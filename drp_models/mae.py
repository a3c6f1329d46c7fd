"""Deconstruct stage: masked autoencoding of atomic actions (Eq. 5) around the DAE.

Masking: in every frame (b, t) a fraction ``mask_ratio`` (rho) of the VALID tokens is hidden,
floor(rho * n_valid) but at least one when the frame has a valid token; invalid tokens are never
masked, visible or scored. With one token per frame (``global_flow``), the same rule runs over the
valid frames of each clip instead, since a frame's only token cannot be predicted from itself.
The encoder sees only the visible valid tokens (and [MAT]). A lightweight decoder (dual-attention
blocks of width ``decoder_dim``) receives the projected encoder outputs, a learned mask token in
place of each hidden token, and its own coordinate/temporal embeddings on every token, and
predicts every patch; the loss scores the masked valid patches only. The decoder always uses both
attention branches: the ablation switches concern the DAE.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from drp_envs.atomic import ATOMIC_KEYS
from drp_models.config import DAEConfig
from drp_models.dae import (
    CoordinateEmbedding,
    DualAttentionBlock,
    DualAttentionEncoder,
    block_masks,
    clip_time,
)
from drp_models.squared_error import squared_error_sum


def atomic_inputs(batch: dict) -> tuple[Tensor, Tensor, Tensor]:
    """(atomic_flow, atomic_coords, atomic_mask) of a batch; ValueError naming a missing key."""
    missing = [k for k in ATOMIC_KEYS if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}; expected keys {list(ATOMIC_KEYS)}")
    return batch["atomic_flow"], batch["atomic_coords"], batch["atomic_mask"]


def mae_loss(pred: Tensor, target: Tensor, masked: Tensor | None = None) -> Tensor:
    """Eq. 5: mean over the masked valid patches of ||u_hat - u||_2^2.

    pred, target [*lead, *patch]; masked bool [*lead], true for the patches to score (the caller
    excludes invalid ones). ``masked=None``: ``pred`` and ``target`` are [N, *patch], the N
    scored patches already gathered. With no scored patch the loss is 0 (still differentiable).
    """
    if pred.shape != target.shape:
        raise ValueError(f"mae_loss: pred {tuple(pred.shape)} != target {tuple(target.shape)}")
    if masked is not None:
        if tuple(pred.shape[: masked.dim()]) != tuple(masked.shape):
            raise ValueError(
                f"mae_loss: masked {tuple(masked.shape)} must match the leading dims of "
                f"{tuple(pred.shape)}"
            )
        # only the scored patches are read (the others of ``target`` may hold anything, e.g.
        # the raw flow of invalid slots)
        pred, target = pred[masked], target[masked]
    return squared_error_sum(pred, target) / max(pred.shape[0], 1)


def random_token_mask(valid: Tensor, ratio: float, generator: torch.Generator | None = None
                      ) -> Tensor:
    """Hide floor(ratio * n_valid) (at least 1 if any) of the valid entries along the last axis.

    valid bool [..., N] -> masked bool [..., N] (masked implies valid). Uses ``generator``.
    """
    gen_device = generator.device if generator is not None else valid.device
    noise = torch.rand(valid.shape, generator=generator, device=gen_device).to(valid.device)
    noise = torch.where(valid, noise, 2.0)  # invalid entries sort last
    rank = noise.argsort(-1).argsort(-1)
    n_valid = valid.sum(-1, keepdim=True)
    n_mask = (n_valid.float() * ratio).floor().long().clamp(min=1)
    n_mask = torch.where(n_valid > 0, n_mask, 0)
    return (rank < n_mask) & valid


class MotionMAE(nn.Module):
    """DAE + lightweight MAE decoder; :meth:`loss` is L_MAE (Eq. 5)."""

    def __init__(self, cfg: DAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = DualAttentionEncoder(cfg)
        dd = cfg.decoder_dim
        self.dec_in = nn.Linear(cfg.dim, dd)
        self.mask_token = nn.Parameter(torch.randn(dd) * 0.02)
        self.dec_coord = CoordinateEmbedding(dd, cfg.coord_frequencies)
        self.dec_temp = nn.Parameter(torch.randn(cfg.max_steps, dd) * 0.02)
        self.dec_blocks = nn.ModuleList(
            DualAttentionBlock(dd, cfg.decoder_heads, cfg.mlp_ratio)
            for _ in range(cfg.decoder_depth)
        )
        self.dec_norm = nn.LayerNorm(dd)
        self.dec_out = nn.Linear(dd, cfg.patch_numel)

    def sample_mask(self, valid: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Which valid tokens to hide: bool [B, T, K] from atomic_mask bool [B, T, K]."""
        if valid.shape[-1] == 1:  # one token per frame: mask over the frames of each clip
            return random_token_mask(valid[..., 0], self.cfg.mask_ratio, generator)[..., None]
        return random_token_mask(valid, self.cfg.mask_ratio, generator)

    def reconstruct(self, flow: Tensor, coords: Tensor, valid: Tensor, masked: Tensor,
                    positions: Tensor | None = None, segments: Tensor | None = None) -> Tensor:
        """Predicted patches [B, T, K, P, P, 2] (flow / flow_scale units), ``masked`` hidden;
        ``valid`` is the bool atomic_mask.

        ``positions`` / ``segments``: the clip's time structure (``dae.clip_time``)."""
        return self._patches(self._decode(flow, coords, valid, masked, positions, segments))

    def _decode(self, flow: Tensor, coords: Tensor, valid: Tensor, masked: Tensor,
                positions: Tensor | None, segments: Tensor | None,
                rows: Tensor | None = None) -> Tensor:
        """The decoder's keypoint tokens [B, T, K, decoder_dim] before its output head; with
        ``rows`` (long [R], of the flattened [B * T * K]) those tokens alone, [R, decoder_dim],
        the last block's output projection and MLP computed for them alone."""
        out = self.encoder(flow, coords, valid, visible=~masked, positions=positions,
                           segments=segments)
        b, t, k = valid.shape
        positions, time_ok = clip_time(self.cfg, b, t, positions, segments, flow.device)
        tok = self.dec_in(out.tokens)
        tok = torch.where(masked[..., None], self.mask_token.to(tok.dtype), tok)
        safe_coords = torch.where(valid[..., None], coords.to(tok.dtype), 0.0)
        temp = self.dec_temp[positions][:, :, None]
        tok = tok + self.dec_coord(safe_coords) + temp
        mat = self.dec_in(out.mat)[:, :, None] + temp
        z = torch.cat([mat, tok], 2)
        key_ok = torch.cat([torch.ones_like(valid[..., :1]), valid], 2)
        allowed = block_masks(time_ok, key_ok)  # Eq. 16, once for all blocks
        if rows is not None:  # the same tokens among the decoder's rows ([MAT] first)
            rows = rows + torch.div(rows, k, rounding_mode="floor") + 1
        last = len(self.dec_blocks) - 1
        for i, block in enumerate(self.dec_blocks):
            z = block(z, key_ok, allowed, rows=rows if i == last else None)
        return z if rows is not None else z[:, :, 1:]

    def _patches(self, tokens: Tensor) -> Tensor:
        """The output head: decoder tokens [..., decoder_dim] -> patches [..., P, P, 2]."""
        p = self.cfg.patch_size
        return self.dec_out(self.dec_norm(tokens)).reshape(*tokens.shape[:-1], p, p, 2)

    def loss(self, batch: dict, generator: torch.Generator | None = None,
             positions: Tensor | None = None, segments: Tensor | None = None
             ) -> tuple[Tensor, dict[str, float]]:
        """L_MAE (Eq. 5) on a batch with atomic_flow / atomic_coords / atomic_mask (bool)
        [B, T, ...] (``positions`` / ``segments``: the clips' time structure, see
        ``dae.clip_time``)."""
        flow, coords, valid = atomic_inputs(batch)
        masked = self.sample_mask(valid, generator)
        # the scored tokens' rows, gathered by index (faster than a boolean index); the
        # decoder's last MLP and output head run on them alone
        rows = masked.reshape(-1).nonzero().squeeze(1)
        pred = self._patches(self._decode(flow, coords, valid, masked, positions, segments,
                                          rows))
        # masked implies valid: no invalid slot is read
        target = flow.flatten(0, 2).index_select(0, rows)
        if self.cfg.flow_scale != 1.0:
            target = target / self.cfg.flow_scale
        loss = mae_loss(pred, target)
        n_valid = valid.sum().item()
        n_masked = pred.shape[0]
        metrics = {
            "mae_loss": loss.item(),
            "mae_masked": float(n_masked),
            "mae_mask_frac": n_masked / max(n_valid, 1),
        }
        return loss, metrics

    def aggregate(self, batch: dict, positions: Tensor | None = None,
                  segments: Tensor | None = None) -> Tensor:
        """a^agg [B, T, dim]: the DAE's [MAT] with every valid token visible (no masking)."""
        flow, coords, mask = atomic_inputs(batch)
        return self.encoder(flow, coords, mask, positions=positions, segments=segments,
                            tokens=False).mat
