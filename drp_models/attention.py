"""Scaled dot-product attention, the one call every attention module of the models makes."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(d)) v over [..., L, d] inputs; ``mask`` bool, True where a query
    may read a key (broadcastable to [..., Lq, Lk]).

    On CPU under bf16 autocast the attention itself runs in float32 (the result is cast back):
    the CPU flash kernel's bf16 backward is about ten times slower than its float32 one."""
    if q.device.type == "cpu" and q.dtype == torch.bfloat16:
        with torch.autocast("cpu", enabled=False):
            out = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask)
        return out.to(q.dtype)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
