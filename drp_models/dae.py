"""Dual-Attention Encoder (DAE, Section 9): atomic-action tokens + [MAT] -> a^agg.

Tokens (Fig. 9): content embedding (Linear over the flattened P x P x 2 flow patch, divided by
``flow_scale``) + coordinate embedding (MLP over Fourier features of (x, y)) + temporal embedding
(learned, indexed by the step in the clip). A learnable [MAT] token, with the temporal embedding,
is prepended to each frame: X_t in R^{(K+1) x d}. After L Dual-Attention Blocks the updated [MAT]
of frame t is a^agg_t.

Deviations from the paper's equations, all for stability or because the paper leaves it open:

- Pre-LN: both attention branches read LayerNorm(Z) (Eq. 17-18 write Attn(Z)); a final LayerNorm
  follows the last block.
- Multi-head attention (``heads``) scaled by 1/sqrt(d_head) instead of one head scaled 1/sqrt(d).
- Validity: a token whose keypoint is invalid (mask 0) or hidden by the MAE is never a key, within
  its frame (intra) nor for later frames (inter); its own inputs are zeroed before embedding, so
  its flow/coords cannot reach any output. Each inter-frame query may always attend to itself, so
  no row of the softmax is empty; [MAT] is always a key, so intra rows are never empty either.
  Returned per-keypoint features of invalid / hidden tokens are set to zero.
- ``use_intra=False`` ("w/o Intra-Atten"): Eq. 17 is removed from every block (no intra-frame
  attention module, parameters or call), so no token reads another token of its frame. Without
  it [MAT] would only ever read the [MAT]s of earlier frames (Eq. 18) and a^agg would carry no
  motion at all; so [MAT] reads its frame by a parameter-free mean of the frame's valid token
  outputs, added to it after the last block (before the final LayerNorm).
- ``use_inter=False`` ("w/o Inter-Atten"): the inter-frame branch is dropped.

There is no positional index over k, so permuting the keypoints permutes the per-keypoint outputs
and leaves [MAT] unchanged; inter-frame attention is causal, so a^agg_t depends on frames <= t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drp_models.attention import attend, attend_stacked
from drp_models.config import DAEConfig
from drp_models.runtime.device import compute_dtype


@dataclass
class DAEOutput:
    """mat: a^agg [B, T, dim] (the updated [MAT]); tokens: per-keypoint features [B, T, K, dim]
    (None when the caller asked for a^agg only)."""

    mat: Tensor
    tokens: Tensor | None


class CoordinateEmbedding(nn.Module):
    """(x, y) in [0, 1] -> Fourier features (sin, cos at 2^i * pi) + raw -> 2-layer MLP."""

    def __init__(self, dim: int, frequencies: int) -> None:
        super().__init__()
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(frequencies), persistent=False)
        in_dim = 2 + 4 * frequencies
        self.net = nn.Sequential(nn.Linear(in_dim, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, coords: Tensor) -> Tensor:
        """coords [..., 2] -> [..., dim]."""
        ang = coords[..., None] * self.freqs  # [..., 2, F]
        feats = torch.cat([coords, ang.sin().flatten(-2), ang.cos().flatten(-2)], -1)
        return self.net(feats)


class Attention(nn.Module):
    """Multi-head attention with separate query and key/value inputs and a boolean mask."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, xq: Tensor, xkv: Tensor, allowed: Tensor) -> Tensor:
        """xq [N, Lq, d], xkv [N, Lk, d], allowed bool broadcastable to [N, 1, Lq, Lk]."""
        if xq is xkv:
            return self.out(attend_stacked(self.project(xq), self.heads, allowed))
        return self.out(self.mix(self.q(xq), self.kv(xkv), allowed))

    def project(self, x: Tensor) -> Tensor:
        """q(x), k(x) and v(x) stacked in the last axis, [..., 3d] (columns q | k | v, as
        :func:`attend_stacked` reads them), by one product with the stacked weights: one pass
        over x, and under autocast one cast of it, instead of two."""
        return F.linear(x, torch.cat([self.q.weight, self.kv.weight]),
                        torch.cat([self.q.bias, self.kv.bias]))

    def mix(self, q: Tensor, kv: Tensor, allowed: Tensor) -> Tensor:
        """The heads' attention of projected queries q [N, Lq, d] over projected keys and
        values kv [N, Lk, 2d]: [N, Lq, d], before the output projection."""
        n, lq, d = q.shape
        h = self.heads
        q = q.reshape(n, lq, h, d // h).transpose(1, 2)
        k, v = kv.reshape(n, -1, 2, h, d // h).permute(2, 0, 3, 1, 4)
        return attend(q, k, v, allowed).transpose(1, 2).reshape(n, lq, d)


def inter_frame_mask(when: Tensor, keys: Tensor) -> Tensor:
    """Eq. 16's mask, the one place it is built: place i of a sequence reads place j where
    ``when`` bool [..., L, L] allows it and j holds a key (``keys`` bool [..., L]); every place
    reads itself. Returns bool [..., L, L]."""
    eye = torch.eye(when.shape[-1], dtype=torch.bool, device=when.device)
    return (when & keys[..., None, :]) | eye


def block_masks(time_ok: Tensor, key_ok: Tensor) -> Tensor:
    """Eq. 16's mask of every token's sequence over the frames, for all blocks of a stack:
    time_ok bool [B or 1, T, T] (``clip_time``), key_ok bool [B, T, N] -> bool [B, N, T, T]."""
    b, t, _ = key_ok.shape
    return inter_frame_mask(time_ok.expand(b, t, t)[:, None], key_ok.permute(0, 2, 1))


@dataclass
class TokenPacking:
    """The tokens of each frame that take part (valid and visible) moved to the front, so that
    the per-token work skips the others: they are never keys and their outputs are discarded,
    so no other output depends on them.

    ok: bool [B, T, V], the packed slots that hold a token (V = the most tokens any frame
    keeps; the rest are padding); full_ok: bool [B, T, K], the tokens that take part; rows:
    long [B * T * V], the row of [B * T * K] each packed slot reads; source: long [B * T * K],
    the packed row each token reads back (B * T * V, a zero row, for those taking no part).

    For the inter-frame attention, which follows each keypoint across the frames where it
    takes part (its track; [MAT]'s track is every frame), over the blocks' rows [B, T, 1 + V]
    ([MAT] first): track_rows: long [B * K * L], the row each place of each keypoint's track
    reads, its frames in time order (L = the longest track; a place past a track's end reads
    a [MAT] row: finite values that are never a key and whose outputs are dropped);
    track_ok: bool [B * K, L], the places that hold a token; track_time: long [B * K, L],
    their frames; track_clip: long [B * K], their clip; untracks: long [B * T * (1 + V)],
    the row of ([MAT]'s tracks [B * T], the keypoints' tracks [B * K * L]) each of the
    blocks' rows reads back. mat_allowed bool [B, 1, T, T] and track_allowed bool
    [B * K, 1, L, L]: the inter-frame attention's masks (Eq. 16) on these tracks, built once
    for all blocks."""

    ok: Tensor
    full_ok: Tensor
    rows: Tensor
    source: Tensor
    track_rows: Tensor
    track_ok: Tensor
    track_time: Tensor
    track_clip: Tensor
    untracks: Tensor
    mat_allowed: Tensor
    track_allowed: Tensor

    @staticmethod
    def of(ok: Tensor, time_ok: Tensor) -> TokenPacking | None:
        """The packing of ok bool [B, T, K] in clips whose frame t reads frame s where
        time_ok bool [B or 1, T, T] (``clip_time``), or None when it would save less than a
        quarter of the slots (the packing's copies would cost more than they save)."""
        b, t, k = ok.shape
        keep = max(int(ok.sum(-1).max()) if ok.numel() else 0, 1)  # one slot at least
        if keep > 0.75 * k:
            return None
        order = (~ok).to(torch.uint8).argsort(dim=-1, stable=True)  # taking part first, k order
        index = order[..., :keep]
        frame = torch.arange(b * t, device=ok.device).reshape(b, t, 1)
        rows = (frame * k + index).reshape(-1)
        slot = order.argsort(-1)  # each keypoint's place in the order: < keep if it takes part
        source = torch.where(ok, frame * keep + slot, b * t * keep).reshape(-1)
        # each keypoint's track: the frames where it takes part, in time order
        when = (~ok).to(torch.uint8).argsort(dim=1, stable=True)  # [B, T, K], its frames first
        length = max(int(ok.sum(1).max()) if ok.numel() else 0, 1)
        track_time = when[:, :length]  # [B, L, K]
        track_ok = ok.gather(1, track_time)
        token_row = torch.where(ok, frame * (keep + 1) + 1 + slot, frame * (keep + 1))
        track_rows = token_row.gather(1, track_time)  # [B, L, K]: the blocks' rows
        place = when.argsort(1)  # each token's place in its track: < length if it takes part
        clip = torch.arange(b, device=ok.device).reshape(b, 1, 1)
        packed_ok = ok.gather(-1, index)
        track_of = (clip * k + index) * length + place.gather(2, index)  # [B, T, V]
        # [MAT]'s tracks first; a padding slot reads its frame's [MAT] (dropped later)
        untracks = torch.cat([frame, torch.where(packed_ok, b * t + track_of, frame)], 2)
        track_ok = track_ok.permute(0, 2, 1).reshape(b * k, length)
        track_time = track_time.permute(0, 2, 1).reshape(b * k, length)
        track_clip = clip.expand(b, k, 1).reshape(-1)
        # Eq. 16 on the tracks: frame t reads frame s (and itself), keys where a token is
        clip_ok = time_ok.expand(b, t, t)
        when = clip_ok[track_clip[:, None, None], track_time[:, :, None], track_time[:, None, :]]
        mat_allowed = inter_frame_mask(clip_ok, ok.new_ones(b, t))  # [MAT]: a key every frame
        return TokenPacking(
            packed_ok, ok, rows, source, track_rows.permute(0, 2, 1).reshape(-1), track_ok,
            track_time, track_clip, untracks.reshape(-1), mat_allowed[:, None],
            inter_frame_mask(when, track_ok)[:, None])

    def pack(self, x: Tensor) -> Tensor:
        """x [B, T, K, *rest] -> [B, T, V, *rest]."""
        b, t, v = self.ok.shape
        flat = x.reshape(-1, *x.shape[3:])
        return flat.index_select(0, self.rows).reshape(b, t, v, *x.shape[3:])

    def unpack(self, x: Tensor) -> Tensor:
        """x [B, T, V, *rest] -> [B, T, K, *rest], zeros where a token takes no part."""
        b, t, k = self.full_ok.shape
        flat = x.reshape(-1, *x.shape[3:])
        flat = torch.cat([flat, flat.new_zeros(1, *x.shape[3:])])
        return flat.index_select(0, self.source).reshape(b, t, k, *x.shape[3:])


class DualAttentionBlock(nn.Module):
    """Eq. 17-19 on Z [B, T, N, d] (N = K + 1, index 0 is [MAT]), with pre-LN attention."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, use_intra: bool = True,
                 use_inter: bool = True) -> None:
        super().__init__()
        self.use_intra, self.use_inter = use_intra, use_inter
        self.norm_intra = nn.LayerNorm(dim) if use_intra else None
        self.intra = Attention(dim, heads) if use_intra else None  # W^intra_{Q,K,V} (Eq. 13)
        self.norm_inter = nn.LayerNorm(dim) if use_inter else None
        self.inter = Attention(dim, heads) if use_inter else None  # W^inter_{Q,K,V} (Eq. 15)
        hidden = int(dim * mlp_ratio)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, z: Tensor, key_ok: Tensor, allowed: Tensor | None = None,
                mat_only: bool = False, packing: TokenPacking | None = None,
                rows: Tensor | None = None) -> Tensor:
        """z [B, T, N, d]; key_ok bool [B, T, N]: which tokens may be attended; allowed bool
        [B, N, T, T]: the inter-frame attention's mask (:func:`block_masks`, built once for all
        blocks; default: one causal clip).

        ``packing``: z holds [MAT] and the packed tokens of :class:`TokenPacking` (N = 1 + V);
        the inter-frame attention, which follows each keypoint across frames, then runs on
        each keypoint's track of the frames where it takes part.

        ``rows``: long [R], the rows of the flattened [B * T * N] whose outputs alone are
        wanted: returns them, [R, d], after their own inter-frame output projection and MLP
        (every token is still a key of both attentions).

        ``mat_only``: return only the [MAT] rows, [B, T, 1, d]. They are the same numbers as
        the full block's: a token's update reads the other tokens only as keys of the
        intra-frame attention, and its inter-frame attention reads only its own earlier rows,
        so the keypoint queries, their inter-frame attention and their MLP can be skipped."""
        b, t, n, d = z.shape
        if mat_only:
            if rows is not None:
                raise ValueError("mat_only and rows are exclusive")
            if not self.use_intra:
                raise ValueError("mat_only needs the intra-frame attention (use_intra)")
            x = self.norm_intra(z).reshape(b * t, n, d)
            ok = key_ok.reshape(b * t, 1, 1, n)
            z = z[:, :, :1] + self.intra(x[:, :1], x, ok).reshape(b, t, 1, d)  # Eq. 17
            key_ok, n = key_ok[:, :, :1], 1
        elif self.use_intra:
            x = self.norm_intra(z).reshape(b * t, n, d)
            ok = key_ok.reshape(b * t, 1, 1, n)
            z = z + self.intra(x, x, ok).reshape(b, t, n, d)  # Eq. 17 (IntraAttn, Eq. 14)
        if self.use_inter:
            qkv = self.inter.project(self.norm_inter(z))
            if packing is not None and not mat_only:  # on the tracks of the tokens taking part
                y = self._inter_on_tracks(qkv, packing)
            else:
                if packing is not None:  # [MAT] alone
                    mask = packing.mat_allowed
                else:
                    if allowed is None:
                        causal = torch.ones(t, t, dtype=torch.bool, device=z.device).tril()
                        allowed = block_masks(causal[None], key_ok)
                    mask = allowed[:, :n].reshape(b * n, 1, t, t)
                qkv = qkv.permute(0, 2, 1, 3).reshape(b * n, t, 3 * d)
                y = attend_stacked(qkv, self.inter.heads, mask)
                y = y.reshape(b, n, t, d).permute(0, 2, 1, 3)
            if rows is not None:
                z, y = _take_rows(z, rows), _take_rows(y, rows)
            z = z + self.inter.out(y)  # Eq. 18
        elif rows is not None:
            z = _take_rows(z, rows)
        return z + self.mlp(self.norm_mlp(z))  # Eq. 19


    def _inter_on_tracks(self, qkv: Tensor, packing: TokenPacking) -> Tensor:
        """Eq. 15-16 over the packed rows' stacked projections qkv [B, T, 1 + V, 3d]: [MAT]
        over every frame, each keypoint over the frames where it takes part (the same numbers
        as over all T frames, whose other keys are masked); returns [B, T, 1 + V, d]."""
        b, t, n, width = qkv.shape
        d, heads = width // 3, self.inter.heads
        mat = attend_stacked(qkv[:, :, 0], heads, packing.mat_allowed)  # [B, T, d]
        places = packing.track_ok.shape[1]
        tracks = qkv.reshape(-1, width).index_select(0, packing.track_rows)
        tracks = attend_stacked(tracks.reshape(-1, places, width), heads,
                                packing.track_allowed)  # [B * K, L, d]
        y = torch.cat([mat.reshape(-1, d), tracks.reshape(-1, d)])
        return y.index_select(0, packing.untracks).reshape(b, t, n, d)


def _take_rows(x: Tensor, rows: Tensor) -> Tensor:
    """x [..., c] -> [R, c], the given rows of its flattened leading axes."""
    return x.reshape(-1, x.shape[-1]).index_select(0, rows)


def clip_time(cfg: DAEConfig, batch: int, steps: int, positions: Tensor | None,
              segments: Tensor | None, device: torch.device) -> tuple[Tensor, Tensor]:
    """(temporal positions long [B, T], time_ok bool [B, T, T]) of a batch of clips.

    By default a clip is one causal sequence with positions 0 .. T-1 (pre-training), so T may
    not exceed ``cfg.max_steps``. With ``segments`` (long [B, T], equal ids for the frames of
    one segment, e.g. one block of an episode) frame t reads only the frames s <= t of its own
    segment, and ``positions`` (long [B, T], each below ``cfg.max_steps``) gives each frame's
    index in its segment; both must then be given."""
    if (positions is None) != (segments is None):
        raise ValueError("positions and segments must be given together")
    causal = torch.ones(steps, steps, dtype=torch.bool, device=device).tril()
    if positions is None:
        if steps > cfg.max_steps:
            raise ValueError(f"clip length T={steps} exceeds DAEConfig.max_steps={cfg.max_steps}")
        return torch.arange(steps, device=device).expand(batch, steps), causal[None]
    same = segments[:, :, None] == segments[:, None, :]
    return positions.long(), same & causal[None]


class DualAttentionEncoder(nn.Module):
    """The DAE: atomic actions of a clip -> DAEOutput(mat=a^agg [B, T, dim], tokens)."""

    def __init__(self, cfg: DAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.patch_proj = nn.Linear(cfg.patch_numel, d)  # content embedding
        self.coord_emb = None
        if cfg.use_coord_emb:
            self.coord_emb = CoordinateEmbedding(d, cfg.coord_frequencies)
        self.temp_emb = None
        if cfg.use_temp_emb:
            self.temp_emb = nn.Parameter(torch.randn(cfg.max_steps, d) * 0.02)
        self.mat_token = nn.Parameter(torch.randn(d) * 0.02)
        self.blocks = nn.ModuleList(
            DualAttentionBlock(d, cfg.heads, cfg.mlp_ratio, cfg.use_intra, cfg.use_inter)
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(d)

    def forward(self, flow: Tensor, coords: Tensor, mask: Tensor,
                visible: Tensor | None = None, positions: Tensor | None = None,
                segments: Tensor | None = None, tokens: bool = True) -> DAEOutput:
        """flow [B, T, K, P, P, 2] (pixels), coords [B, T, K, 2], mask bool [B, T, K] (True:
        valid), as :class:`drp_envs.atomic.TokenSpec` describes them (checked where the data
        enters, not here); visible: optional bool [B, T, K], False for tokens hidden by the
        MAE; positions and segments: optional long [B, T], see :func:`clip_time` (default: one
        causal clip). ``tokens=False``: a^agg only (``DAEOutput.tokens`` is None), the last
        block computed for [MAT] alone (the same a^agg, with less work)."""
        b, t, k = mask.shape
        positions, time_ok = clip_time(self.cfg, b, t, positions, segments, flow.device)
        ok = mask if visible is None else mask & visible
        dtype = self.patch_proj.weight.dtype
        # the tokens that take part (valid, visible) packed to the front of each frame when
        # that saves work (the MAE's pass: half of them are hidden)
        packing = TokenPacking.of(ok, time_ok)
        flow = flow.reshape(b, t, k, -1)
        if packing is not None:
            flow, coords, ok = packing.pack(flow), packing.pack(coords), packing.ok
        # the patches in the dtype the embedding computes in (a copy: the caller's flow is not
        # touched); the slots that hold no token (invalid or hidden; padding when packed)
        # zeroed in place, a pass over their rows alone rather than a fill of every patch
        flow = flow.to(compute_dtype(flow.device, dtype), copy=packing is None,
                       memory_format=torch.contiguous_format)
        empty = (~ok).reshape(-1).nonzero().squeeze(1)
        flow.view(-1, flow.shape[-1]).index_fill_(0, empty, 0.0)
        # content embedding of flow / flow_scale, the scale folded into the weight (a division
        # over every patch value cost more than the product itself)
        proj = self.patch_proj
        tok = F.linear(flow, proj.weight / self.cfg.flow_scale, proj.bias)
        if self.coord_emb is not None:
            tok = tok + self.coord_emb(torch.where(ok[..., None], coords.to(dtype), 0.0))
        mat = self.mat_token.expand(b, t, 1, -1)
        if self.temp_emb is not None:
            temp = self.temp_emb[positions][:, :, None]
            tok, mat = tok + temp, mat + temp
        z = torch.cat([mat, tok], 2)
        key_ok = torch.cat([torch.ones_like(ok[..., :1]), ok], 2)
        allowed = None if packing is not None else block_masks(time_ok, key_ok)
        # Without intra-frame attention [MAT] pools the last block's token outputs (below).
        mat_only = not tokens and self.cfg.use_intra
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            z = block(z, key_ok, allowed, mat_only=mat_only and i == last, packing=packing)
        if not self.cfg.use_intra:  # [MAT] reads its frame by a mean of the valid tokens
            weight = ok[..., None].to(z.dtype)
            pooled = (z[:, :, 1:] * weight).sum(2) / weight.sum(2).clamp(min=1.0)
            z = torch.cat([z[:, :, :1] + pooled[:, :, None], z[:, :, 1:]], 2)
        if not tokens:
            return DAEOutput(mat=self.norm(z[:, :, 0]), tokens=None)
        z = self.norm(z)
        if packing is not None:
            return DAEOutput(mat=z[:, :, 0], tokens=packing.unpack(z[:, :, 1:]))
        return DAEOutput(mat=z[:, :, 0], tokens=torch.where(ok[..., None], z[:, :, 1:], 0.0))
