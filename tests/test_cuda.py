"""CUDA-only checks (``pytest -m cuda``; skipped on machines without a GPU): the fine-tuning
and pre-training updates under bf16 autocast, and replay flow codes dequantised on the GPU."""

import numpy as np
import pytest
import torch

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


def test_default_device_is_the_gpu():
    from drp_models.runtime.device import default_device

    assert default_device().type == "cuda"


def test_finetune_update_under_bf16_autocast_with_the_intrinsic_bonus():
    from agents.model.behavior import ActorCritic
    from agents.model.config import FinetuneConfig
    from agents.model.variants import get_variant
    from agents.model.world_model import WorldModel
    from drp_models.config import get_preset
    from drp_models.model import DRPModel
    from tests.test_world_model import make_batch

    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/WalkerRun-v0", "tiny", agg_window=4)
    assert cfg.performance.amp and cfg.intrinsic_weight > 0
    wm = WorldModel(cfg, get_variant("drp"), 6, DRPModel(get_preset("small")), device="cuda")
    ac = ActorCritic(wm.rssm.feature_dim, 6, cfg).to("cuda")
    for seed in range(2):
        metrics, post = wm.train_step(make_batch(a=6, seed=seed))
        metrics.update(ac.train_step(wm, post))
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    assert wm.intrinsic.queue.dtype == torch.float32 and wm.intrinsic.queue_count > 0


def test_pretrain_losses_under_autocast():
    from drp_models.config import get_preset
    from drp_models.model import DRPModel
    from drp_models.runtime.device import autocast
    from tests.test_latent_dynamics import synthetic_clips

    torch.manual_seed(0)
    model = DRPModel(get_preset("small")).cuda()
    batch = {k: v.cuda() for k, v in synthetic_clips(b=2, t=4).items()}
    with autocast("cuda"):
        loss, metrics = model.losses(batch, torch.Generator(device="cuda").manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss) and all(np.isfinite(v) for v in metrics.values())


def test_flow_codes_dequantised_on_the_gpu_match_the_cpu():
    from agents.run.replay import dequantize_flow, quantize_flow

    flow = np.random.default_rng(0).normal(size=(3, 16, 16, 16, 2)).astype(np.float32)
    codes, scale = quantize_flow(flow)
    on_gpu = dequantize_flow(torch.as_tensor(codes).cuda(), torch.as_tensor(scale).cuda())
    np.testing.assert_allclose(on_gpu.cpu().numpy(), dequantize_flow(codes, scale), rtol=1e-6)
