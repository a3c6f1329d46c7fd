"""The IPV context c of an image decoder p(o_t | s_t, c): the ASDM's decoder in fine-tuning
(Eq. 9), and the decoder of IPV's action-free latent model in its pre-training.

A context encoder reads ONE random frame of each training sequence; its feature maps enter the
image decoder by cross-attention at the 8 x 8 and 16 x 16 stages (query: the decoder's map;
key/value: the context map of the same resolution; 75% of the key/value tokens dropped while
training). The dynamics and the policy never see the context: only the decoder does.

Conv shapes: the DreamerV2 widths ``cnn_depth * (1, 2, 4, 8)`` with 4 x 4 kernels and stride 2, as
in the image encoder, but padded (padding 1) so that a 64 x 64 frame gives exactly 32, 16, 8 and
4 pixel maps; the decoder mirrors it (Linear -> 4 x 4 -> 8 -> 16 -> 32 -> 64). The cross-attention
stages are the decoder maps of 8 x 8 and 16 x 16 (for another image size divisible by 16, the
maps of image/8 and image/4).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drp_models.attention import attend
from drp_models.config import ImageConfig
from drp_models.networks import conv_transpose_by_phases, preprocess
from drp_models.runtime.device import computes_in_cpu_bf16


class ContextEncoder(nn.Module):
    """Conv encoder of the context frame; returns its feature maps, finest first.

    ``forward(pixels [B, H, W, 3] uint8 or float)`` -> list of maps [B, C_i, H_i, W_i] for the
    stages 32, 16, 8, 4 (at 64 x 64).
    """

    def __init__(self, image_cfg: ImageConfig) -> None:
        super().__init__()
        s, d = image_cfg.image_size, image_cfg.cnn_depth
        if s % 16:
            raise ValueError(f"ContextEncoder needs an image size divisible by 16, got {s}")
        self.image_size, self.channels = s, image_cfg.channels
        widths = [image_cfg.channels, d, 2 * d, 4 * d, 8 * d]
        self.stages = nn.ModuleList(
            nn.Sequential(nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.ELU())
            for cin, cout in zip(widths[:-1], widths[1:], strict=True)
        )

    def forward(self, pixels: Tensor) -> list[Tensor]:
        """Feature maps of the context frame, one per stage."""
        s = self.image_size
        if tuple(pixels.shape[-3:]) != (s, s, self.channels) or pixels.dim() != 4:
            raise ValueError(
                f"ContextEncoder expects [B, {s}, {s}, {self.channels}], got {tuple(pixels.shape)}"
            )
        x = preprocess(pixels) if pixels.dtype == torch.uint8 else pixels.float()
        x = x.permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
        maps = []
        for stage in self.stages:
            x = stage(x)
            maps.append(x)
        return maps


class CrossAttention(nn.Module):
    """Decoder map (query) attends to the context map (key/value); residual; drops kv tokens.

    The context is one map per sequence while the queries are the maps of its T frames, so the
    key/value side (LayerNorm and projection, both per token) is computed once per sequence and
    gathered for each frame: the same function as projecting a per-frame copy, T times cheaper.
    """

    def __init__(self, channels: int, heads: int, drop: float) -> None:
        super().__init__()
        self.drop = drop
        self.heads = heads
        self.norm_q = nn.LayerNorm(channels)
        self.norm_kv = nn.LayerNorm(channels)
        self.attn = nn.MultiheadAttention(channels, heads, batch_first=True)

    def forward(self, x: Tensor, context: Tensor, frames: int = 1) -> Tensor:
        """``x`` [B * frames, C, H, W] decoder maps (the frames of sequence b are rows
        b * frames .. b * frames + frames - 1); ``context`` [B, C, H', W'] one map per sequence
        -> [B * frames, C, H, W]."""
        n, c, h, w = x.shape
        b = context.shape[0]
        if n != b * frames:
            raise ValueError(f"CrossAttention: {n} query maps for {b} contexts x {frames} frames")
        heads, dh = self.heads, c // self.heads
        wq, wk, wv = self.attn.in_proj_weight.chunk(3)
        bq, bk, bv = self.attn.in_proj_bias.chunk(3)
        q = F.linear(self.norm_q(x.flatten(2).transpose(1, 2)), wq, bq)  # [n, HW, C]
        kv_in = self.norm_kv(context.flatten(2).transpose(1, 2))  # [B, L, C]
        k, v = F.linear(kv_in, wk, bk), F.linear(kv_in, wv, bv)
        tokens = k.shape[1]
        rows = torch.arange(b, device=x.device).repeat_interleave(frames)  # sequence of each row
        if self.training and self.drop > 0:
            keep = max(1, int(round(tokens * (1.0 - self.drop))))
            idx = torch.rand(n, tokens, device=x.device).argsort(dim=1)[:, :keep]
            k, v = k[rows[:, None], idx], v[rows[:, None], idx]  # [n, keep, C]
        else:
            k, v = k[rows], v[rows]
        q = q.reshape(n, -1, heads, dh).transpose(1, 2)
        k = k.reshape(n, -1, heads, dh).transpose(1, 2)
        v = v.reshape(n, -1, heads, dh).transpose(1, 2)
        out = attend(q, k, v).transpose(1, 2).reshape(n, h * w, c)
        out = self.attn.out_proj(out)
        return x + out.transpose(1, 2).reshape(n, c, h, w)


class ContextDecoder(nn.Module):
    """p(o_t | s_t, c): image mean from the ASDM feature, with context cross-attention.

    Args:
        feature_dim: width of the ASDM feature (deter + stoch).
        image_cfg: ``drp_models.config.ImageConfig`` (image_size, channels, cnn_depth).
        heads: attention heads (must divide 2 * cnn_depth).
        context_drop: fraction of context tokens dropped in training (IPV: 0.75).
    """

    def __init__(self, feature_dim: int, image_cfg: ImageConfig, heads: int = 4,
                 context_drop: float = 0.75) -> None:
        super().__init__()
        s, d = image_cfg.image_size, image_cfg.cnn_depth
        if s % 16:
            raise ValueError(f"ContextDecoder needs an image size divisible by 16, got {s}")
        if (2 * d) % heads:
            raise ValueError(f"heads ({heads}) must divide 2 * cnn_depth ({2 * d})")
        self.feature_dim, self.image_size, self.channels = feature_dim, s, image_cfg.channels
        self.depth, self.base = d, s // 16
        self.linear = nn.Linear(feature_dim, 8 * d * self.base * self.base)
        widths = [8 * d, 4 * d, 2 * d, d]
        self.ups = nn.ModuleList(
            nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1), nn.ELU())
            for cin, cout in zip(widths[:-1], widths[1:], strict=True)
        )
        self.out = nn.ConvTranspose2d(d, image_cfg.channels, 4, stride=2, padding=1)
        # ups[0] gives image/8 (8 x 8 at 64) with 4d channels, ups[1] image/4 (16 x 16) with 2d.
        self.cross = nn.ModuleList(
            [CrossAttention(4 * d, heads, context_drop), CrossAttention(2 * d, heads, context_drop)]
        )

    def forward(self, feat: Tensor, context_maps: list[Tensor]) -> Tensor:
        """``feat`` [B, T, F] (or [B, F]); ``context_maps`` from :class:`ContextEncoder` on one
        frame per batch element -> image mean [B, T, H, W, 3] in the [-0.5, 0.5] scale."""
        if feat.shape[-1] != self.feature_dim:
            raise ValueError(
                f"ContextDecoder expects [..., {self.feature_dim}], got {tuple(feat.shape)}"
            )
        squeeze = feat.dim() == 2
        if squeeze:
            feat = feat.unsqueeze(1)
        b, t = feat.shape[:2]
        # context maps at the 8 x 8 (index 2) and 16 x 16 (index 1) stages, one per sequence
        ctx = [context_maps[2], context_maps[1]]
        x = self.linear(feat.reshape(b * t, -1)).reshape(b * t, 8 * self.depth, self.base,
                                                         self.base)
        x = x.contiguous(memory_format=torch.channels_last)  # faster (transposed) convs on CPU
        phases = computes_in_cpu_bf16(x)  # the last two upsamplings (docs/speed.md)
        for i, (conv, act) in enumerate(self.ups):
            x = act(conv_transpose_by_phases(x, conv) if phases and i == 2 else conv(x))
            if i < 2:
                x = self.cross[i](x, ctx[i], frames=t)
        x = (conv_transpose_by_phases(x, self.out) if phases else self.out(x)).permute(0, 2, 3, 1)
        x = x.reshape(b, t, self.image_size, self.image_size, self.channels)
        return x[:, 0] if squeeze else x
