"""Variants: each removes what its name says (inspected on the built agent), loads what it says
from which weights, trains what it says with which loss; bad input fails before training."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.adapter import Adapter, MLPProjection
from agents.config import FinetuneConfig
from agents.finetuner import Finetuner
from agents.variants import VARIANTS, check_pretrained_config, get_variant
from agents.world_model import WorldModel
from drp_models.config import get_preset
from drp_models.context import ContextDecoder
from drp_models.model import DRPModel
from drp_models.networks import ConvDecoder, ConvEncoder
from drp_models.pretrained import save_pretrained

TINY = dict(horizon=2, seq_len=3, agg_window=3)


def model_config_for(name: str):
    """A small-preset ModelConfig with the switches variant ``name`` needs."""
    variant = get_variant(name)
    cfg = get_preset("small")
    dae = dataclasses.replace(cfg.dae, **variant.dae_switches)
    return dataclasses.replace(cfg, dae=dae, action_source=variant.action_source,
                               context=variant.context)


def make_batch(k: int, b=2, t=3, a=4, seed=0):
    rng = np.random.default_rng(seed)
    first = np.zeros((b, t), bool)
    first[:, 0] = True
    return {"pixels": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
            "atomic_flow": rng.normal(size=(b, t, k, 16, 16, 2)).astype(np.float32),
            "atomic_coords": rng.uniform(size=(b, t, k, 2)).astype(np.float32),
            "atomic_mask": np.ones((b, t, k), np.float32),
            "action": rng.uniform(-1, 1, (b, t, a)).astype(np.float32),
            "reward": rng.normal(size=(b, t)).astype(np.float32),
            "is_first": first, "is_terminal": np.zeros((b, t), bool)}


def build(name: str, env: str = "DRP/Reach-v0", **overrides) -> WorldModel:
    torch.manual_seed(0)
    variant = get_variant(name)
    model = DRPModel(model_config_for(name)) if variant.has_stack else None
    if model is not None:
        check_pretrained_config(variant, model.config)
    cfg = FinetuneConfig.for_env(env, "tiny", **{**TINY, **overrides})
    if variant.decoder == "pretrained":  # the ASDM must be the size of the pre-trained RSSM
        r = model.config.rssm
        rssm = dataclasses.replace(cfg.rssm, deter=r.deter, hidden=r.hidden, stoch=r.stoch,
                                   classes=r.classes)
        cfg = dataclasses.replace(cfg, rssm=rssm, cnn_depth=model.config.image.cnn_depth)
    return WorldModel(cfg, variant, 4, model, seed=0)


def _reached(module: torch.nn.Module) -> bool:
    return any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in module.parameters())


def _grads_of(wm: WorldModel, loss: torch.Tensor) -> dict[str, bool]:
    wm.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    out = {"asdm": _reached(wm.rssm), "reward": _reached(wm.reward)}
    if wm.pretrained is not None:
        dyn = wm.pretrained.dynamics
        out.update(encoder=_reached(dyn.encoder), stack_rssm=_reached(dyn.rssm),
                   dae=_reached(wm.pretrained.mae.encoder))
    return out


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_trains_what_it_says(name):
    """Losses present, what each one's gradient reaches, the bridge and the decoder, rates."""
    variant = get_variant(name)
    wm = build(name)
    k = 1 if name == "global-flow" else 16
    losses, metrics, _ = wm.losses(make_batch(k))
    want = {"action"} | ({"mae"} if variant.uses_dae else set()) | (
        {"dyn"} if variant.has_stack and variant.dyn_loss else set())
    assert set(losses) == want
    reach = _grads_of(wm, losses["action"])
    assert reach["asdm"] and reach["reward"]
    if variant.has_stack:
        # L_action reaches the stack exactly where z_grad is "stack" (the default; APV / IPV
        # keep it whatever the config says)
        assert reach["stack_rssm"] == (wm.z_grad == "stack")
        detached = build(name, z_grad="detached")
        assert detached.z_grad == ("stack" if name in ("apv", "ipv") else "detached")
    if "dyn" in losses:
        reach = _grads_of(wm, losses["dyn"])
        assert reach["stack_rssm"] and reach["encoder"] and not reach["asdm"]
        assert reach["dae"] == variant.uses_dae  # L_dyn^ft reaches the DAE through a^agg
    if "mae" in losses:
        reach = _grads_of(wm, losses["mae"])
        assert reach["dae"] and not reach["stack_rssm"] and not reach["asdm"]
    bridge = {"adapter": Adapter, "mlp": MLPProjection}.get(variant.adapter)
    if name == "scratch":
        assert wm.bridge is None and isinstance(wm.encoder, ConvEncoder)
    elif bridge is None:
        assert isinstance(wm.bridge, torch.nn.Identity)
    else:
        assert type(wm.bridge) is bridge
    if variant.decoder == "pretrained":
        assert wm.decoder is wm.pretrained.dynamics.decoder
        assert wm.context_encoder is wm.pretrained.dynamics.context_encoder
        assert (wm.context_encoder is None) == (name == "apv")
        assert isinstance(wm.decoder, ContextDecoder if name == "ipv" else ConvDecoder)
    else:
        assert isinstance(wm.decoder, ContextDecoder) and wm.context_encoder is not None
        if wm.pretrained is not None:
            assert wm.decoder is not wm.pretrained.dynamics.decoder
    lr = {n: o.param_groups[0]["lr"] for n, o in wm.optimizers.items()}
    cfg = wm.config
    expected = {"drp": (cfg.dae_lr, cfg.dynamics_lr), "no-pre": (cfg.model_lr, cfg.model_lr),
                "no-dyn": (cfg.dae_lr, cfg.model_lr), "apv": (None, cfg.model_lr),
                "ipv": (None, cfg.model_lr), "scratch": (None, None)}
    dae_lr, dyn_lr = expected.get(name, (cfg.dae_lr, cfg.dynamics_lr))
    assert lr.get("dae") == dae_lr and lr.get("dynamics") == dyn_lr
    # no parameter is stepped by two optimizers
    ids = [id(p) for o in wm.optimizers.values() for g in o.param_groups for p in g["params"]]
    assert len(ids) == len(set(ids))
    metrics, post = wm.train_step(make_batch(k, seed=1))
    assert all(np.isfinite(v) for v in metrics.values())


def test_mlp_projection_and_adapter_share_their_output_head():
    """The MLP projection ablation changes the adapter only: both end in LayerNorm + ELU."""
    feat = torch.randn(5, 200 + 16 * 16)
    outs = []
    for name in ("drp", "mlp-adapter"):
        bridge = build(name).bridge
        assert isinstance(bridge.out_norm, torch.nn.LayerNorm)
        with torch.no_grad():
            out = bridge(feat)
        outs.append(out)
        assert float(out.min()) > -1.0  # ELU after the norm
        pre = torch.where(out > 0, out, torch.log1p(out))  # ELU undone
        # a fresh LayerNorm: every row has mean 0 and standard deviation 1
        torch.testing.assert_close(pre.mean(-1), torch.zeros(5), atol=1e-4, rtol=0)
        torch.testing.assert_close(pre.std(-1, unbiased=False), torch.ones(5), atol=1e-3,
                                   rtol=0)
    assert not torch.allclose(outs[0], outs[1])


def test_apv_freezes_its_stack_in_warm_up_on_meta_world_only():
    for env, frozen in (("DRP/Reach-v0", True), ("DRP/WalkerRun-v0", False)):
        wm = build("apv", env=env, warmup_updates=2)
        before = [p.detach().clone() for p in wm.pretrained.dynamics.encoder.parameters()]
        rssm_before = [p.detach().clone() for p in wm.rssm.parameters()]
        wm.train_step(make_batch(16))
        same = all(torch.equal(a, b) for a, b in
                   zip(before, wm.pretrained.dynamics.encoder.parameters(), strict=True))
        assert same == frozen
        assert not all(torch.equal(a, b) for a, b in
                       zip(rssm_before, wm.rssm.parameters(), strict=True))


def _bundle(tmp_path, name: str, schedule: str, seed: int):
    torch.manual_seed(seed)
    model = DRPModel(model_config_for(name))
    return save_pretrained(model, tmp_path / f"{name}-{schedule}-{seed}",
                           extra={"pretrain": {"schedule": schedule}}), model


def test_which_weights_each_variant_loads(tmp_path):
    """drp loads the whole bundle; no-dyn the MAE-only bundle's DAE with a new latent dynamics
    model (and refuses a bundle whose DAE saw L_dyn); no-pre loads nothing."""
    full, full_model = _bundle(tmp_path, "drp", "sequential", 1)
    mae, mae_model = _bundle(tmp_path, "no-dyn", "deconstruct", 2)
    common = dict(preset="tiny", seed=0, seq_len=3, agg_window=3)

    def same(a, b):
        return all(torch.equal(x.cpu(), y.cpu()) for x, y in
                   zip(a.parameters(), b.parameters(), strict=True))

    ft = Finetuner.from_env("DRP/Reach-v0", pretrained=full, variant="drp", **common)
    pre = ft.world_model.pretrained
    assert same(pre.mae, full_model.mae) and same(pre.dynamics, full_model.dynamics)
    ft.close()
    ft = Finetuner.from_env("DRP/Reach-v0", pretrained=mae, variant="no-dyn", **common)
    pre = ft.world_model.pretrained
    assert same(pre.mae, mae_model.mae) and not same(pre.dynamics, mae_model.dynamics)
    ft.close()
    with pytest.raises(ValueError, match="schedule 'sequential'"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=full, variant="no-dyn", **common)
    ft = Finetuner.from_env("DRP/Reach-v0", variant="no-pre", **common)
    pre = ft.world_model.pretrained
    assert not same(pre.mae, full_model.mae) and not same(pre.mae, mae_model.mae)
    ft.close()


def test_unknown_variant_lists_names():
    with pytest.raises(ValueError, match="valid variants: drp, scratch, no-pre, apv, ipv"):
        get_variant("dreamer")
    with pytest.raises(ValueError, match="unknown variant"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=None, variant="nope")


def test_config_mismatch_messages():
    with pytest.raises(ValueError, match="action_source is 'none'"):
        check_pretrained_config(get_variant("drp"), model_config_for("apv"))
    with pytest.raises(ValueError, match="action_source is 'mat'"):
        check_pretrained_config(get_variant("ipv"), get_preset("small"))
    with pytest.raises(ValueError, match="context is False"):
        check_pretrained_config(get_variant("ipv"), model_config_for("apv"))
    with pytest.raises(ValueError, match="context is True"):
        check_pretrained_config(get_variant("apv"), model_config_for("ipv"))
    with pytest.raises(ValueError, match="dae.use_coord_emb is True"):
        check_pretrained_config(get_variant("no-coord-emb"), get_preset("small"))
    with pytest.raises(ValueError, match="dae.use_inter is False"):
        check_pretrained_config(get_variant("drp"), model_config_for("no-inter"))


def test_incompatible_or_foreign_checkpoint_fails_before_training(small_pretrained, tmp_path):
    with pytest.raises(ValueError, match="does not match variant 'no-intra'"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=small_pretrained, variant="no-intra")
    (tmp_path / "junk").mkdir()
    with pytest.raises(ValueError, match="not a DRP pre-trained checkpoint"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=tmp_path / "junk")
    (tmp_path / "junk" / "model.safetensors").write_bytes(b"not weights")
    (tmp_path / "junk" / "config.json").write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match="not a .*DRP pre-trained"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=tmp_path / "junk")


def _pixels_only(**kwargs):
    return gym.wrappers.FilterObservation(gym.make("DRP/Reach-v0", **kwargs), ["pixels"])


def test_env_without_atomic_observations_fails_before_training(small_pretrained):
    if "AgentsTest/PixelsOnly-v0" not in gym.registry:
        gym.register("AgentsTest/PixelsOnly-v0", entry_point=_pixels_only)
    with pytest.raises(ValueError, match="needs atomic-action observations"):
        Finetuner.from_env("AgentsTest/PixelsOnly-v0", pretrained=small_pretrained)
    with pytest.raises(ValueError, match="Dict observations with 'pixels'"):
        Finetuner.from_env("CartPole-v1", variant="scratch")
    with pytest.raises(ValueError, match="cannot make environment"):
        Finetuner.from_env("DRP/NoSuchTask-v0", variant="scratch")


def test_shipped_bundles_fit_the_variants_that_name_them():
    """Every variant that starts from pre-trained weights has its bundle shipped, and the bundle
    passes that variant's config check (action source, context decoder, DAE switches, schedule)."""
    from drp_models.pretrained import read_pretrained, shipped_names

    pretrained = [v for v in VARIANTS.values() if v.pretrained]
    assert {v.weights for v in pretrained} - set(shipped_names()) == set()
    for variant in pretrained:
        info = read_pretrained(variant.weights)
        check_pretrained_config(variant, info.config, source=variant.weights,
                                schedule=info.schedule)
