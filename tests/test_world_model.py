"""Adapter, IPV context decoder and the fine-tuning world model (Eq. 7-9)."""

import numpy as np
import pytest
import torch

from agents.model.adapter import Adapter, MLPProjection
from agents.model.config import FinetuneConfig
from agents.model.variants import get_variant
from agents.model.world_model import WorldModel
from drp_models.config import ImageConfig, get_preset
from drp_models.context import ContextDecoder, ContextEncoder
from drp_models.model import DRPModel


def make_batch(b=2, t=4, a=4, k=16, p=16, seed=0):
    rng = np.random.default_rng(seed)
    first = np.zeros((b, t), bool)
    first[:, 0] = True
    mask = np.ones((b, t, k), np.float32)
    mask[:, 0] = 0.0  # reset step: no previous frame
    return {"pixels": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
            "atomic_flow": rng.normal(size=(b, t, k, p, p, 2)).astype(np.float32),
            "atomic_coords": rng.uniform(size=(b, t, k, 2)).astype(np.float32),
            "atomic_mask": mask,
            "action": rng.uniform(-1, 1, (b, t, a)).astype(np.float32),
            "reward": rng.normal(size=(b, t)).astype(np.float32),
            "is_first": first, "is_terminal": np.zeros((b, t), bool)}


def test_adapter_shapes_and_all_paths_trainable():
    torch.manual_seed(0)
    adapter = Adapter(deter=12, stoch=4, classes=5, out_dim=10, group_dim=8, heads=2)
    z = torch.nn.functional.one_hot(torch.randint(0, 5, (3, 7, 4)), 5).float().flatten(-2)
    feat = torch.cat([torch.randn(3, 7, 12), z], -1)
    out = adapter(feat)
    assert out.shape == (3, 7, 10) and torch.isfinite(out).all()
    out.square().sum().backward()
    assert all(p.grad is not None for p in adapter.parameters())
    # the structured path (group tokens, attention, FiLM) and the gate learn from the start
    for part in (adapter.group_embed, adapter.attn, adapter.film[1], adapter.gate, adapter.base):
        assert sum(float(p.grad.abs().sum()) for p in part.parameters()) > 0
    with pytest.raises(ValueError, match="Adapter expects"):
        adapter(torch.randn(3, 11))
    proj = MLPProjection(32, 10)
    assert proj(feat).shape == (3, 7, 10)


def test_context_decoder_uses_context_and_drops_tokens_in_training():
    torch.manual_seed(0)
    cfg = ImageConfig(cnn_depth=4)
    enc, dec = ContextEncoder(cfg), ContextDecoder(20, cfg, heads=2, context_drop=0.75)
    frames = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    maps = enc(frames)
    assert [tuple(m.shape[-2:]) for m in maps] == [(32, 32), (16, 16), (8, 8), (4, 4)]
    feat = torch.randn(2, 3, 20)
    dec.eval()
    out = dec(feat, maps)
    assert out.shape == (2, 3, 64, 64, 3)
    torch.testing.assert_close(out, dec(feat, maps))  # no dropping in eval
    other = enc(torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8))
    assert not torch.allclose(out, dec(feat, other))  # the context reaches the image
    dec.train()
    assert not torch.allclose(dec(feat, maps), dec(feat, maps))  # 75% kv tokens dropped
    with pytest.raises(ValueError):
        dec(torch.randn(2, 3, 21), maps)


@pytest.fixture(scope="module")
def drp_world_model():
    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny")
    return WorldModel(cfg, get_variant("drp"), 4, DRPModel(get_preset("small")), seed=0)


def test_drp_train_step_runs_eq_7_8_9_with_the_bonus_in_the_reward_target(drp_world_model,
                                                                          monkeypatch):
    """One update optimises L_MAE^ft, L_dyn^ft and L_action; L_dyn^ft's gradient reaches the
    DAE through a^agg; the reward head regresses r_t + lambda * bonus_t."""
    wm = drp_world_model
    batch = make_batch()
    losses, _, _ = wm.losses(batch)
    wm.zero_grad(set_to_none=True)
    losses["dyn"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0
               for p in wm.pretrained.mae.encoder.parameters())
    bonus = torch.full((2, 4), 3.0)
    monkeypatch.setattr(wm, "intrinsic", lambda feat: bonus)
    tensors = wm.to_torch(batch)
    with torch.no_grad():
        z_post, _ = wm.pretrained.dynamics.observe(tensors["pixels"], wm.aggregate(tensors),
                                                   tensors["is_first"])
        z_feat = wm.pretrained.dynamics.rssm.feature(z_post)
        torch.manual_seed(3)
        _, m, post = wm.action_loss(tensors, z_feat)
        pred = wm.reward(wm.rssm.feature(post)).squeeze(-1)
    target = tensors["reward"] + wm.config.intrinsic_weight * bonus
    expected = float((0.5 * (pred - target) ** 2).mean())
    assert m["wm/loss_reward"] == pytest.approx(expected, rel=1e-4)
    assert m["wm/intrinsic_bonus"] == pytest.approx(3.0)
    dae_before = [p.detach().clone() for p in wm.pretrained.mae.parameters()]
    monkeypatch.undo()
    metrics, post = wm.train_step(batch)
    for key in ("dae/loss_mae_ft", "dyn/loss_dyn_ft", "wm/loss_action", "wm/loss_image",
                "wm/loss_reward", "wm/kl", "wm/intrinsic_bonus"):
        assert np.isfinite(metrics[key]), key
    assert post.deter.shape == (2, 4, 16) and not post.deter.requires_grad
    assert any(not torch.equal(a, b) for a, b in zip(dae_before, wm.pretrained.mae.parameters(),
                                                     strict=True))


def test_mae_fraction_scores_a_random_subset_of_the_sequences():
    """mae_fraction < 1: L_MAE^ft (Eq. 7) is the loss of ceil(fraction * B) distinct sequences
    of the batch, drawn anew each update; at 1 every sequence, and no draw is made."""
    from drp_models.latent_dynamics import sample_rows

    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", mae_fraction=0.5)
    wm = WorldModel(cfg, get_variant("drp"), 4, DRPModel(get_preset("small")), seed=0)
    batch = wm.to_torch(make_batch(b=4, seed=5))
    state = wm.generator.get_state()
    loss, m = wm.mae_loss(batch)
    # 8 of the 16 valid tokens of each of frames 1-3 (frame 0 has none) of two sequences
    assert m["mae_masked"] == 2 * 3 * 8
    wm.generator.set_state(state)
    rows = sample_rows(4, 0.5, wm.generator, "cpu")
    assert rows.shape == (2,) and len(set(rows.tolist())) == 2
    wm.config.mae_fraction = 1.0
    ref, _ = wm.mae_loss({k: v[rows] for k, v in batch.items()})
    torch.testing.assert_close(loss, ref)
    picks = set()
    for _ in range(20):
        picks.add(tuple(sample_rows(4, 0.5, wm.generator, "cpu").tolist()))
    assert len(picks) > 1  # a new subset each update
    state = wm.generator.get_state()
    assert sample_rows(4, 1.0, wm.generator, "cpu") is None
    assert torch.equal(state, wm.generator.get_state())
    assert wm.mae_loss(batch)[1]["mae_masked"] == 4 * 3 * 8
    with pytest.raises(ValueError, match="mae_fraction"):
        FinetuneConfig(mae_fraction=0.0)


def test_online_filter_reproduces_the_training_posterior(drp_world_model, monkeypatch):
    """Filtering a sequence step by step (acting) gives the posterior states the training path
    computes on the whole sequence, for the pre-trained model (z) and the ASDM (s). Sampling is
    made deterministic (the mode) and both paths run in float32 (the training path's bf16
    autocast would round differently), so that the two paths can be compared."""
    from drp_models.rssm import RSSM

    def mode(self, logits):
        idx = logits.argmax(-1)
        return torch.nn.functional.one_hot(idx, self.cfg.classes).to(logits.dtype).flatten(-2)

    monkeypatch.setattr(RSSM, "_sample", mode)
    wm = drp_world_model
    monkeypatch.setattr(wm.config.performance, "amp", False)
    raw = make_batch(b=2, t=5, seed=4)
    raw["is_first"][1, 3] = True  # an episode boundary inside the second sequence
    batch = wm.to_torch(raw)
    with torch.no_grad():
        z_post, _ = wm.pretrained.dynamics.observe(batch["pixels"], wm.aggregate(batch),
                                                   batch["is_first"])
        _, _, s_post = wm.losses(raw)
        state = wm.initial_filter(2)
        for t in range(5):
            obs = {k: batch[k][:, t] for k in ("pixels", "atomic_flow", "atomic_coords",
                                               "atomic_mask")}
            state = wm.filter_step(state, obs, batch["action"][:, t], batch["is_first"][:, t])
            torch.testing.assert_close(state.z.deter, z_post.deter[:, t], atol=1e-5, rtol=0)
            torch.testing.assert_close(state.z.logits, z_post.logits[:, t], atol=1e-4, rtol=0)
            torch.testing.assert_close(state.s.deter, s_post.deter[:, t], atol=1e-5, rtol=0)


def test_scratch_world_model_loss_goes_down():
    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", model_lr=1e-3)
    wm = WorldModel(cfg, get_variant("scratch"), 4, seed=0)
    batch = make_batch(seed=2)
    # smooth frames (a colour ramp per sequence) instead of noise, so there is something to learn
    ramp = np.linspace(0, 1, 64, dtype=np.float32)[None, None, :, None, None]
    colour = np.random.default_rng(3).uniform(size=(2, 1, 1, 1, 3)).astype(np.float32)
    batch["pixels"] = np.broadcast_to(255 * ramp * colour, (2, 4, 64, 64, 3)).astype(np.uint8)
    const = 64 * 64 * 3 * 0.5 * np.log(2 * np.pi)  # the Gaussian NLL's constant per frame
    first = wm.train_step(batch)[0]
    assert "wm/intrinsic_bonus" not in first and "dae/loss_mae_ft" not in first
    for _ in range(15):
        last = wm.train_step(batch)[0]
    assert last["wm/loss_action"] - const < 0.7 * (first["wm/loss_action"] - const)


def _decoder_world_model(preset: str, variant: str = "drp", context: bool = False):
    torch.manual_seed(0)
    model_cfg = get_preset("small")
    if context:
        import dataclasses

        model_cfg = dataclasses.replace(model_cfg, context=True)
    pretrained = DRPModel(model_cfg)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", preset, decoder_init="pretrained")
    return WorldModel(cfg, get_variant(variant), 4, pretrained, seed=0)


def test_decoder_init_pretrained_starts_the_asdm_decoder_from_a_copy_of_the_stacks():
    """Algorithm 2 line 1: the ASDM's p(o | s, c) starts as the pre-trained decoder, a copy
    (Eq. 9 trains it, Eq. 8 the original): equal values, separate tensors."""
    wm = _decoder_world_model("small")  # the ASDM's feature has the pre-trained RSSM's width
    original = wm.pretrained.dynamics.decoder
    assert type(wm.decoder) is type(original) and wm.context_encoder is None
    for (name, mine), theirs in zip(wm.decoder.state_dict().items(),
                                    original.state_dict().values(), strict=True):
        assert torch.equal(mine, theirs), name
        assert mine.data_ptr() != theirs.data_ptr(), name
    owned = {id(p) for p in wm.asdm_parameters()}
    assert all(id(p) in owned for p in wm.decoder.parameters())
    assert not any(id(p) in owned for p in original.parameters())
    wm.train_step(make_batch(t=26))
    assert any(not torch.equal(a, b) for a, b in zip(wm.decoder.state_dict().values(),
                                                     original.state_dict().values(),
                                                     strict=True))


def test_decoder_init_pretrained_gives_a_new_first_layer_where_the_widths_differ():
    wm = _decoder_world_model("tiny")  # ASDM feature 16 + 4 x 4 against the bundle's 456
    original = wm.pretrained.dynamics.decoder
    assert wm.decoder.linear.in_features == wm.rssm.feature_dim != original.feature_dim
    assert torch.equal(wm.decoder.net[-1].weight, original.net[-1].weight)
    recon = wm.decoder(torch.zeros(2, 3, wm.rssm.feature_dim))
    assert recon.shape == (2, 3, 64, 64, 3)


def test_decoder_init_pretrained_copies_a_context_decoder_with_its_encoder():
    wm = _decoder_world_model("small", variant="no-pre", context=True)
    assert isinstance(wm.decoder, ContextDecoder) and isinstance(wm.context_encoder,
                                                                  ContextEncoder)
    assert wm.context_encoder is not wm.pretrained.dynamics.context_encoder


def test_decoder_init_fresh_builds_a_new_context_decoder():
    torch.manual_seed(0)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "small")
    assert cfg.decoder_init == "fresh"
    wm = WorldModel(cfg, get_variant("drp"), 4, DRPModel(get_preset("small")), seed=0)
    assert isinstance(wm.decoder, ContextDecoder) and isinstance(wm.context_encoder,
                                                                  ContextEncoder)
    with pytest.raises(ValueError, match="decoder_init"):
        FinetuneConfig.for_env("DRP/Reach-v0", "small", decoder_init="pre-trained")
