"""Scaled dot-product attention, the calls every attention module of the models makes:
:func:`attend` of separate queries, keys and values, :func:`attend_stacked` for the
self-attention of one projection."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from drp_models.runtime.device import no_autocast

# On CPU, keys up to this many are attended by plain products and a softmax: at the models'
# short axes (a frame's 9-17 tokens, a clip's 25-32 frames, 16 context tokens) the flash
# kernel's fixed costs outweigh its work; at the longer axes (the a^agg pass's 55-56 frames,
# the context decoder's 64 keys) the flash kernel is as fast or faster (docs/speed.md).
CPU_WRITTEN_OUT_MAX_KEYS = 32
# Below this many keys torch's CPU softmax takes a scalar path, slower (with its backward) than
# the few vectorised operations of :class:`ShortRowSoftmax`; from 16 on (one AVX-512 vector of
# float32) the library softmax is faster (docs/speed.md).
CPU_SHORT_ROW_KEYS = 16


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(d)) v over [..., L, d] inputs; ``mask`` bool, True where a query
    may read a key (broadcastable to [..., Lq, Lk]; every row must allow a key).

    On CPU under bf16 autocast the attention itself runs in float32 (the result is cast back):
    the CPU flash kernel's bf16 backward is far slower than its float32 one (docs/speed.md)."""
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


def attend_stacked(qkv: Tensor, heads: int, mask: Tensor | None = None) -> Tensor:
    """Self-attention of the queries, keys and values of one projection, stacked in its last
    axis: qkv [N, L, 3 * d] with columns (q | k | v), each ``heads`` heads of d / heads;
    ``mask`` bool broadcastable to [N, 1, L, L] (as :func:`attend`'s). Returns [N, L, d], the
    heads merged (head-major columns, as the inputs'): the same numbers as :func:`attend` of
    the three slices.

    On CPU at key axes of up to :data:`CPU_WRITTEN_OUT_MAX_KEYS` one autograd function
    (:class:`StackedSelfAttention`) does the work: one cast and copy of qkv into the products'
    layout, one of the result back, and the three gradients written side by side into one
    buffer that is cast once. Through the three slices, the backward pass would cast each
    gradient apart, then zero-fill and add the projection's gradient slice by slice
    (docs/speed.md has the measurement)."""
    n, length, width = qkv.shape
    if width % (3 * heads):
        raise ValueError(f"attend_stacked: last axis {width} is not 3 x heads ({heads}) x d_head")
    d = width // 3
    if qkv.device.type == "cpu" and length <= CPU_WRITTEN_OUT_MAX_KEYS:
        bias = None if mask is None else _mask_bias(mask, _attention_dtype(qkv.dtype))
        with no_autocast(qkv.device):
            return StackedSelfAttention.apply(qkv, heads, bias)
    q, k, v = qkv.view(n, length, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
    return attend(q, k, v, mask).transpose(1, 2).reshape(n, length, d)


def _mask_bias(mask: Tensor, dtype: torch.dtype) -> Tensor:
    """The boolean mask as an additive bias of its shape: 0 where True, -inf where False."""
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill_(~mask, float("-inf"))


def _attention_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the CPU attention computes in: float32 for half-width inputs."""
    return torch.float32 if dtype in (torch.bfloat16, torch.float16) else dtype


class StackedSelfAttention(torch.autograd.Function):
    """:func:`attend_stacked`'s CPU written-out path: softmax(q k^T / sqrt(d_head) + bias) v
    for qkv [N, L, 3 * d], computed in float32 (or the input's wider dtype); bias: the
    additive mask, broadcastable to [N, heads, L, L], or None."""

    @staticmethod
    def forward(ctx, qkv: Tensor, heads: int, bias: Tensor | None) -> Tensor:  # type: ignore[override]
        n, length, width = qkv.shape
        dh = width // (3 * heads)
        # [3, N, heads, L, d_head] in the compute dtype: each of q, k, v a contiguous batch
        # (a copy in every case: the queries are scaled in place below)
        stacked = qkv.view(n, length, 3, heads, dh).permute(2, 0, 3, 1, 4).to(
            _attention_dtype(qkv.dtype), copy=True, memory_format=torch.contiguous_format)
        q, k, v = (x.view(n * heads, length, dh) for x in stacked)
        q.mul_(dh ** -0.5)  # the scale on the queries, in place (the backward reads q scaled)
        scores = torch.bmm(q, k.transpose(1, 2))
        if bias is not None:
            scores.view(n, heads, length, length).add_(bias)
        weights = _short_row_softmax(scores) if length < CPU_SHORT_ROW_KEYS else scores.softmax(-1)
        out = torch.bmm(weights, v).view(n, heads, length, dh)
        ctx.save_for_backward(stacked, weights)
        ctx.dtype = qkv.dtype
        # back in [N, L, heads, d_head] order, where the heads merge by a view
        out = out.transpose(1, 2).to(qkv.dtype, memory_format=torch.contiguous_format)
        return out.reshape(n, length, heads * dh)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        stacked, weights = ctx.saved_tensors
        _, n, heads, length, dh = stacked.shape
        with no_autocast(grad.device):
            g = grad.view(n, length, heads, dh).transpose(1, 2).to(
                stacked.dtype, memory_format=torch.contiguous_format).reshape(n * heads, length, dh)
            q, k, v = (x.view(n * heads, length, dh) for x in stacked)  # q scaled
            grads = torch.empty_like(stacked)
            dq, dk, dv = (x.view(n * heads, length, dh) for x in grads)
            torch.bmm(weights.transpose(1, 2), g, out=dv)
            dscores = _softmax_grad(weights, torch.bmm(g, v.transpose(1, 2)))
            torch.bmm(dscores, k, out=dq)
            dq.mul_(dh ** -0.5)
            torch.bmm(dscores.transpose(1, 2), q, out=dk)
            # one cast back into qkv's layout [N, L, 3, heads, d_head]
            out = grads.permute(1, 3, 0, 2, 4).to(ctx.dtype, memory_format=torch.contiguous_format)
        return out.reshape(n, length, 3 * heads * dh), None, None


def _written_out(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None) -> Tensor:
    """The same function as ``F.scaled_dot_product_attention`` by products and a softmax.

    A single query (the a^agg pass's [MAT] rows) takes broadcast products and sums: as batched
    products of one row, the backward would run slow outer products (docs/speed.md)."""
    single = q.shape[-2] == 1
    q = q * q.shape[-1] ** -0.5
    scores = (q * k).sum(-1).unsqueeze(-2) if single else torch.matmul(q, k.transpose(-1, -2))
    if mask is not None:  # an additive -inf bias, not broadcast over the heads: its gradient
        # is the scores' own (a masked fill would be masked again in the backward pass)
        scores = scores + _mask_bias(mask, scores.dtype)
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
        y = _short_row_softmax(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (y,) = ctx.saved_tensors
        return _softmax_grad(y, grad)


def _short_row_softmax(x: Tensor) -> Tensor:
    """softmax over the last axis by four whole-tensor operations (a new tensor)."""
    e = (x - x.amax(-1, keepdim=True)).exp_()
    return e.div_(e.sum(-1, keepdim=True))


def _softmax_grad(y: Tensor, grad: Tensor) -> Tensor:
    """The gradient at the softmax's input, y * (g - sum(g * y)), for its output y and the
    gradient g at the output."""
    gy = grad * y
    return gy.sub_(y * gy.sum(-1, keepdim=True))
