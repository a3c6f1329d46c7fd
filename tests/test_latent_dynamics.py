"""Latent dynamics model, DRPModel and config presets: shapes, stages, gradients, learning."""

import dataclasses
import json

import pytest
import torch

from drp_models.config import (
    DAEConfig,
    ModelConfig,
    RSSMConfig,
    config_from_dict,
    config_to_dict,
    get_preset,
)
from drp_models.latent_dynamics import LatentDynamicsModel
from drp_models.model import DRPModel
from drp_models.runtime.device import autocast, default_device


def synthetic_clips(b: int = 2, t: int = 4, k: int = 16, p: int = 16, seed: int = 0) -> dict:
    """Seeded clips of a square moving at a per-clip velocity, with matching flow patches."""
    g = torch.Generator().manual_seed(seed)
    vel = torch.randn(b, 2, generator=g) * 2.0
    flow = vel[:, None, None, None, None, :].expand(b, t, k, p, p, 2)
    flow = flow + 0.05 * torch.randn(b, t, k, p, p, 2, generator=g)
    mask = torch.rand(b, t, k, generator=g) > 0.25
    mask[:, 0] = 0.0
    pixels = torch.zeros(b, t, 64, 64, 3, dtype=torch.uint8)
    start = torch.randint(10, 40, (b, 2), generator=g)
    for i in range(b):
        for j in range(t):
            x, y = (start[i] + vel[i] * j).round().long().clamp(0, 52).tolist()
            pixels[i, j, y:y + 12, x:x + 12] = torch.tensor([255, 128, 0], dtype=torch.uint8)
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "pixels": pixels,
        "atomic_flow": flow.contiguous(),
        "atomic_coords": torch.rand(b, t, k, 2, generator=g),
        "atomic_mask": mask,
        "is_first": is_first,
    }


def test_presets_and_config_round_trip():
    for name in ("paper", "small"):
        cfg = get_preset(name)
        assert config_from_dict(json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    paper = get_preset("paper")
    assert (paper.rssm.deter, paper.rssm.hidden, paper.rssm.stoch, paper.rssm.classes) == (
        1024, 1024, 32, 32)
    assert paper.rssm.kl_balance == 0.8 and paper.kl_weight == 1.0
    assert paper.image.image_size == 64 and paper.action_dim == paper.dae.dim
    custom = dataclasses.replace(paper, action_source="none", detach_agg=True,
                                 dae=DAEConfig(global_flow=True))
    back = config_from_dict(config_to_dict(custom))
    assert back == custom and back.dae.num_points == 1 and back.action_dim == 0


def test_config_errors():
    with pytest.raises(ValueError, match="paper, small"):
        get_preset("huge")
    with pytest.raises(ValueError, match="unknown keys"):
        config_from_dict({"rssm": {"deterr": 3}})
    with pytest.raises(ValueError, match="action_source"):
        ModelConfig(action_source="actions")
    with pytest.raises(ValueError, match="kl_balance"):
        RSSMConfig(kl_balance=1.5)


def test_autocast_choice_per_device():
    """bf16 autocast: on CUDA by default; on CPU only when asked and the CPU has native bf16;
    no_autocast turns it off inside an autocast region."""
    from drp_models.runtime.device import cpu_bf16_supported, no_autocast

    assert default_device().type == ("cuda" if torch.cuda.is_available() else "cpu")
    with autocast("cpu"):
        assert not torch.is_autocast_enabled("cpu")
    with autocast("cpu", cpu=True):
        assert torch.is_autocast_enabled("cpu") == cpu_bf16_supported()
        if cpu_bf16_supported():
            assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
        with no_autocast("cpu"):
            assert not torch.is_autocast_enabled("cpu")
            assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_latent_dynamics_shapes_action_and_action_free():
    batch = synthetic_clips(b=2, t=4)
    torch.manual_seed(0)
    cfg = get_preset("small")
    model = LatentDynamicsModel(cfg)
    a_agg = torch.randn(2, 4, cfg.dae.dim)
    loss, metrics, post = model.loss(batch["pixels"], a_agg, batch["is_first"])
    assert torch.isfinite(loss) and metrics["kl"] >= 0
    assert post.deter.shape == (2, 4, cfg.rssm.deter)
    pred = model.imagine_open_loop(batch["pixels"], a_agg, batch["is_first"], context_steps=2)
    assert pred.shape == (2, 2, 64, 64, 3)
    with pytest.raises(ValueError, match="a_agg"):
        model.loss(batch["pixels"], None, batch["is_first"])
    free = LatentDynamicsModel(dataclasses.replace(cfg, action_source="none"))
    assert free.rssm.action_dim == 0
    post, prior = free.observe(batch["pixels"], None, batch["is_first"])
    assert prior.logits.shape == (2, 4, cfg.rssm.stoch, cfg.rssm.classes)
    pred = free.imagine_open_loop(batch["pixels"], None, batch["is_first"], 3, horizon=2)
    assert pred.shape == (2, 2, 64, 64, 3)


def test_stages_and_detach_agg_gradients():
    batch = synthetic_clips(b=1, t=3)
    torch.manual_seed(0)
    cfg = get_preset("small")
    for detach in (False, True):
        model = DRPModel(dataclasses.replace(cfg, detach_agg=detach))
        loss, metrics = model.losses(batch, stages=("recompose",))
        loss.backward()
        grad = model.mae.encoder.mat_token.grad
        reached = grad is not None and grad.abs().sum().item() > 0
        assert reached != detach  # L_dyn trains the DAE through a^agg unless detach_agg
        assert "mae_loss" not in metrics and "dyn_loss" in metrics
    loss, metrics = model.losses(batch, torch.Generator().manual_seed(0), stages=("deconstruct",))
    assert "dyn_loss" not in metrics and metrics["loss"] == pytest.approx(metrics["mae_loss"])
    with pytest.raises(ValueError, match="stages"):
        model.losses(batch, stages=("reconstruct",))


def test_joint_pretraining_losses_fall():
    batch = synthetic_clips(b=2, t=4)
    torch.manual_seed(0)
    model = DRPModel(get_preset("small"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-5)
    gen = torch.Generator().manual_seed(0)
    history = []
    for _ in range(60):
        loss, metrics = model.losses(batch, gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 100.0)
        opt.step()
        history.append((metrics["mae_loss"], metrics["dyn_loss"]))
    first, last = history[0], history[-1]
    assert last[0] < 0.7 * first[0], history  # L_MAE (Eq. 5)
    assert last[1] < first[1] - 300.0, history  # L_dyn (Eq. 6), in nats per frame
