"""Scaled dot-product attention, the one call every attention module of the models makes."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from drp_models.runtime.device import no_autocast

# On CPU, keys up to this many are attended by plain products and a softmax: at the models'
# short axes (a frame's 9-17 tokens, a clip's 25-32 frames, 16 context tokens) the flash
# kernel's fixed costs outweigh its work (the pre-training Deconstruct step, all short axes,
# 1.38x faster this way); at 56 keys and more the flash kernel is kept (docs/speed.md).
CPU_WRITTEN_OUT_MAX_KEYS = 32
# Below this many keys torch's CPU softmax takes a scalar path, about four times slower (with
# its backward) than the few vectorised operations of :class:`ShortRowSoftmax`; from 16 on
# (one AVX-512 vector of float32) the library softmax is faster (docs/speed.md).
CPU_SHORT_ROW_KEYS = 16


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(d)) v over [..., L, d] inputs; ``mask`` bool, True where a query
    may read a key (broadcastable to [..., Lq, Lk]; every row must allow a key).

    On CPU under bf16 autocast the attention itself runs in float32 (the result is cast back):
    the CPU flash kernel's bf16 backward is about ten times slower than its float32 one."""
    if q.device.type != "cpu":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    dtype = q.dtype
    with no_autocast(q.device):
        if dtype == torch.bfloat16:  # the casts also lay out the rows the products read
            q, k, v = (x.to(torch.float32, memory_format=torch.contiguous_format)
                       for x in (q, k, v))
        if k.shape[-2] <= CPU_WRITTEN_OUT_MAX_KEYS:
            out = _written_out(q, k, v, mask)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    if out.dtype == dtype:
        return out
    if out.dim() == 4:  # cast back into [N, L, heads, d] order, where the callers merge heads
        return out.transpose(1, 2).to(dtype, memory_format=torch.contiguous_format).transpose(1, 2)
    return out.to(dtype)


def _written_out(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None) -> Tensor:
    """The same function as ``F.scaled_dot_product_attention`` by products and a softmax.

    A single query (the a^agg pass's [MAT] rows) takes broadcast products and sums: as batched
    products of one row, the backward's outer products run about twice as long."""
    single = q.shape[-2] == 1
    q = q * q.shape[-1] ** -0.5
    scores = (q * k).sum(-1).unsqueeze(-2) if single else torch.matmul(q, k.transpose(-1, -2))
    if mask is not None:  # an additive -inf bias, not broadcast over the heads: its gradient
        # is the scores' own (a masked fill would be masked again in the backward pass)
        bias = torch.zeros(mask.shape, dtype=scores.dtype, device=scores.device)
        scores = scores + bias.masked_fill_(~mask, float("-inf"))
    if scores.shape[-1] < CPU_SHORT_ROW_KEYS:
        weights = ShortRowSoftmax.apply(scores)
    else:
        weights = scores.softmax(-1)
    if single:
        return (weights.transpose(-1, -2) * v).sum(-2, keepdim=True)
    return torch.matmul(weights, v)


class ShortRowSoftmax(torch.autograd.Function):
    """softmax over the last axis, and its backward y * (g - sum(g * y)), by a handful of
    whole-tensor operations: for rows shorter than :data:`CPU_SHORT_ROW_KEYS`."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        e = (x - x.amax(-1, keepdim=True)).exp_()
        y = e.div_(e.sum(-1, keepdim=True))
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (y,) = ctx.saved_tensors
        gy = grad * y
        return gy.sub_(y * gy.sum(-1, keepdim=True))
