"""inplace_activations: the networks' ELUs in place compute the same losses and gradients."""

import contextlib

import pytest
import torch
from torch import nn

from drp_models.config import apply_ablation, get_preset
from drp_models.model import DRPModel
from drp_models.runtime.inplace import inplace_activations
from tests.test_latent_dynamics import synthetic_clips


def _losses_and_grads(model: DRPModel, batch, inplace: bool, bf16: bool):
    inplace_activations(model, inplace)
    model.zero_grad(set_to_none=True)
    torch.manual_seed(1)
    masking = torch.Generator().manual_seed(0)
    amp = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    with amp:
        loss, _ = model.losses(batch, generator=masking, stages=("deconstruct", "recompose"))
    loss.backward()
    grads = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
    return loss.detach(), grads.double()


@pytest.mark.parametrize("ablation", [None, "context"])
def test_inplace_elus_give_the_same_losses_and_gradients(ablation):
    torch.manual_seed(0)
    cfg = get_preset("small")
    if ablation is not None:
        cfg = apply_ablation(apply_ablation(cfg, "action-free"), ablation)
    model = DRPModel(cfg).train()
    batch = synthetic_clips(b=2, t=6)
    loss, grads = _losses_and_grads(model, batch, inplace=False, bf16=False)
    loss_in, grads_in = _losses_and_grads(model, batch, inplace=True, bf16=False)
    assert torch.allclose(loss_in, loss, rtol=1e-6)
    assert ((grads_in - grads).norm() / grads.norm()).item() < 1e-6
    # under bf16 autocast the derivative is read from the bf16 output: a small change, well
    # inside what bf16 itself moves the gradients by
    _, grads_bf16 = _losses_and_grads(model, batch, inplace=False, bf16=True)
    _, grads_bf16_in = _losses_and_grads(model, batch, inplace=True, bf16=True)
    bf16_moves = ((grads_bf16 - grads).norm() / grads.norm()).item()
    inplace_moves = ((grads_bf16_in - grads_bf16).norm() / grads.norm()).item()
    assert inplace_moves < 0.25 * bf16_moves


def test_inplace_activations_sets_and_clears_the_sequential_elus():
    model = DRPModel(get_preset("small"))
    elus = [m for m in model.modules() if isinstance(m, nn.ELU)]
    assert inplace_activations(model) == len(elus) > 0
    assert all(m.inplace for m in elus)
    assert inplace_activations(model, False) == len(elus)
    assert not any(m.inplace for m in elus)
    # an ELU that a module calls itself is not a Sequential's child: left as it is
    loose = nn.ModuleDict({"act": nn.ELU(), "seq": nn.Sequential(nn.Linear(2, 2), nn.ELU())})
    assert inplace_activations(loose) == 1
    assert not loose["act"].inplace and loose["seq"][1].inplace
