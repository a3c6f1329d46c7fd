"""Variants: each removes what its name says (inspected on the built agent), loads what it says
from which weights, trains what it says with which loss; bad input fails before training."""

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.model.adapter import Adapter, MLPProjection
from agents.model.config import FinetuneConfig
from agents.model.variants import VARIANTS, check_pretrained_config, get_variant
from agents.model.world_model import WorldModel
from agents.run.finetuner import Finetuner
from drp_models.config import apply_ablation, get_preset
from drp_models.context import ContextDecoder
from drp_models.model import DRPModel
from drp_models.networks import ConvDecoder, ConvEncoder
from drp_models.pretrained import save_pretrained

TINY = dict(horizon=2, seq_len=3, agg_window=3)


# The `drp pretrain --ablation ...` switches each variant's bundle is pre-trained with
# (docs/variants.md): written here, not read from the variant, so that the variant's config check
# is held to what pre-training makes. no-dyn's bundle differs by its schedule, not its config.
PRETRAIN_ABLATIONS = {
    "drp": (), "no-pre": (), "no-dyn": (), "mlp-adapter": (),
    "apv": ("action-free",), "ipv": ("action-free", "context"),
    "no-coord-emb": ("no-coord-emb",), "no-temp-emb": ("no-temp-emb",),
    "no-intra": ("no-intra",), "no-inter": ("no-inter",), "global-flow": ("global-flow",),
}


def model_config_for(name: str):
    """The small-preset ModelConfig that pre-training makes for variant ``name``'s bundle."""
    cfg = get_preset("small")
    for ablation in PRETRAIN_ABLATIONS[name]:
        cfg = apply_ablation(cfg, ablation)
    return cfg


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
        # L_action's gradient reaches the stack under the ASDM (its image encoder, its RSSM and,
        # through a^agg, the DAE) with z_grad="stack" and none of it with "detached"; APV / IPV
        # train their stack with L_action whatever the config says (as published)
        for z_grad in ("stack", "detached"):
            other = build(name, z_grad=z_grad)
            reach_z = _grads_of(other, other.losses(make_batch(k))[0]["action"])
            want = z_grad == "stack" or name in ("apv", "ipv")
            assert reach_z["stack_rssm"] == want and reach_z["encoder"] == want
            assert reach_z["dae"] == (want and variant.uses_dae)
            assert reach_z["asdm"] and reach_z["reward"]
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
    """The MLP projection ablation changes the adapter only: every other part of the world
    model has the same parameter names and shapes (the pre-trained stack the same values), the
    bridges have the same output width, and both end in LayerNorm + ELU."""
    feat = torch.randn(5, 200 + 16 * 16)
    models = {name: build(name) for name in ("drp", "mlp-adapter")}
    states = {name: wm.state_dict() for name, wm in models.items()}
    rest = {name: {k: tuple(v.shape) for k, v in state.items() if not k.startswith("bridge.")}
            for name, state in states.items()}
    assert rest["drp"] == rest["mlp-adapter"]
    assert all(torch.equal(states["drp"][k], states["mlp-adapter"][k])
               for k in rest["drp"] if k.startswith("pretrained."))
    bridge_keys = [{k for k in state if k.startswith("bridge.")} for state in states.values()]
    assert bridge_keys[0] != bridge_keys[1]
    assert type(models["drp"].bridge) is Adapter
    assert type(models["mlp-adapter"].bridge) is MLPProjection
    outs = []
    for wm in models.values():
        bridge = wm.bridge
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
    assert outs[0].shape == outs[1].shape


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


def test_each_pretrained_config_fits_exactly_the_variants_pretrained_so():
    """The config one pre-training command makes is accepted by the variants whose bundle that
    command makes, and refused (naming the variant) by every other variant with a stack."""
    stacked = [name for name, v in VARIANTS.items() if v.has_stack]
    assert set(PRETRAIN_ABLATIONS) == set(stacked)  # a new variant says how it is pre-trained
    for bundle in stacked:
        config = model_config_for(bundle)
        for name in stacked:
            if PRETRAIN_ABLATIONS[name] == PRETRAIN_ABLATIONS[bundle]:
                check_pretrained_config(get_variant(name), config)
            else:
                with pytest.raises(ValueError, match=f"does not match variant '{name}'"):
                    check_pretrained_config(get_variant(name), config)


def test_schedule_is_checked_only_where_known_and_needed():
    """``schedule=None`` (the bundle records none) is not refused for its schedule, and every
    other check still runs; a known schedule is held to the variant's (no-dyn: "deconstruct");
    a variant that needs none takes any."""
    no_dyn, drp = get_variant("no-dyn"), get_variant("drp")
    config = model_config_for("no-dyn")
    for schedule in (None, "deconstruct"):
        check_pretrained_config(no_dyn, config, schedule=schedule)
    with pytest.raises(ValueError, match="schedule 'sequential', the variant needs "
                       "'deconstruct'"):
        check_pretrained_config(no_dyn, config, schedule="sequential")
    for schedule in (None, "sequential", "deconstruct"):
        check_pretrained_config(drp, config, schedule=schedule)
    with pytest.raises(ValueError, match="dae.use_inter is False") as err:
        check_pretrained_config(no_dyn, model_config_for("no-inter"), schedule=None)
    assert "schedule" not in str(err.value).split(". Pre-train")[0]


@pytest.mark.parametrize("extra", [{}, {"pretrain": {"steps": 10}}],
                         ids=["no-record", "record-without-schedule"])
def test_bundle_without_a_schedule_loads(tmp_path, extra):
    """A bundle whose config.json records no pre-training schedule (written by save_pretrained
    without one, or by a pre-training that did not record it) is taken by the variant that needs
    one (no-dyn: its DAE loaded, a new latent dynamics model) as well as by drp; its config is
    still checked."""
    torch.manual_seed(3)
    model = DRPModel(model_config_for("no-dyn"))
    folder = save_pretrained(model, tmp_path / "bundle", extra=extra)
    assert "schedule" not in json.dumps(json.loads((folder / "config.json").read_text())["extra"])
    common = dict(preset="tiny", seed=0, seq_len=3, agg_window=3)

    def same(a, b):
        return all(torch.equal(x.cpu(), y.cpu()) for x, y in
                   zip(a.parameters(), b.parameters(), strict=True))

    for name, dynamics_kept in (("no-dyn", False), ("drp", True)):
        ft = Finetuner.from_env("DRP/Reach-v0", pretrained=folder, variant=name, **common)
        try:
            pre = ft.world_model.pretrained
            assert pre.pretrained_info.schedule is None
            assert same(pre.mae, model.mae)
            assert same(pre.dynamics, model.dynamics) == dynamics_kept
        finally:
            ft.close()
    with pytest.raises(ValueError, match="does not match variant 'no-inter'"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=folder, variant="no-inter", **common)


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
