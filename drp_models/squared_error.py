"""The sum of squared errors that the reconstruction losses (Eq. 5, and the image term of
Eq. 6 and 8) are built on, as one autograd function.

Forward: one cast of the prediction to float32, one in-place subtraction and one dot product;
backward: one cast and one in-place product per input that needs a gradient. The library's
``mse_loss(pred.float(), target, reduction="sum")`` makes a float32 copy of a bf16 prediction
and more passes over it, forward and backward: slower on CPU at the MAE's sizes
(docs/speed.md).
"""

from __future__ import annotations

import torch
from torch import Tensor


def squared_error_sum(pred: Tensor, target: Tensor) -> Tensor:
    """sum((pred - target)^2) over every element, a float32 (or float64) scalar; pred and
    target of one shape, any floating dtypes (each gradient comes back in its input's)."""
    if pred.shape != target.shape:
        raise ValueError(f"squared_error_sum: {tuple(pred.shape)} != {tuple(target.shape)}")
    return SquaredErrorSum.apply(pred, target)


class SquaredErrorSum(torch.autograd.Function):
    """sum((pred - target)^2) in float32 (or wider), its gradients in the inputs' dtypes."""

    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor) -> Tensor:  # type: ignore[override]
        dtype = torch.promote_types(torch.promote_types(pred.dtype, target.dtype),
                                    torch.float32)
        diff = pred.to(dtype, copy=True, memory_format=torch.contiguous_format).sub_(target)
        diff = diff.reshape(-1)
        ctx.save_for_backward(diff)
        ctx.dtypes, ctx.shape = (pred.dtype, target.dtype), pred.shape
        return torch.dot(diff, diff)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None]:  # type: ignore[override]
        (diff,) = ctx.saved_tensors
        grads: list[Tensor | None] = [None, None]
        for i, sign in enumerate((2.0, -2.0)):
            if ctx.needs_input_grad[i]:  # a copy: the saved diff stays as it is
                grads[i] = diff.view(ctx.shape).to(ctx.dtypes[i], copy=True).mul_(sign * grad)
        return grads[0], grads[1]
