"""Variants: every baseline/ablation builds and updates; bad input fails before training."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.behavior import ActorCritic
from agents.config import FinetuneConfig
from agents.finetuner import Finetuner
from agents.variants import VARIANTS, check_pretrained_config, get_variant
from agents.world_model import WorldModel
from drp_models.config import get_preset
from drp_models.model import DRPModel

TINY = dict(horizon=2, seq_len=3)


def model_config_for(name: str):
    """A small-preset ModelConfig with the switches variant ``name`` needs."""
    variant = get_variant(name)
    cfg = get_preset("small")
    dae = dataclasses.replace(cfg.dae, **variant.dae_switches)
    return dataclasses.replace(cfg, dae=dae, action_source=variant.action_source)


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


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_builds_and_runs_two_updates(name):
    torch.manual_seed(0)
    variant = get_variant(name)
    model = None
    if variant.pretrained:
        model = DRPModel(model_config_for(name))
        check_pretrained_config(variant, model.config)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", **TINY)
    wm = WorldModel(cfg, variant, 4, model, seed=0)
    ac = ActorCritic(wm.rssm.feature_dim, 4, cfg)
    k = model.config.dae.num_points if model is not None else 16
    for step in range(2):
        metrics, post = wm.train_step(make_batch(k, seed=step))
        metrics.update(ac.train_step(wm, post))
        assert all(np.isfinite(v) for v in metrics.values()), metrics
    assert ("dae/loss_mae_ft" in metrics) == variant.uses_dae
    assert ("dyn/loss_dyn_ft" in metrics) == variant.pretrained
    if name == "no-dyn":  # re-initialised latent dynamics model learns at the model lr
        assert wm.optimizers["dynamics"].param_groups[0]["lr"] == cfg.model_lr


def test_unknown_variant_lists_names():
    with pytest.raises(ValueError, match="valid variants: drp, scratch, ipv"):
        get_variant("dreamer")
    with pytest.raises(ValueError, match="unknown variant"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=None, variant="nope")


def test_config_mismatch_messages():
    with pytest.raises(ValueError, match="action_source is 'none'"):
        check_pretrained_config(get_variant("drp"), model_config_for("ipv"))
    with pytest.raises(ValueError, match="action_source is 'mat'"):
        check_pretrained_config(get_variant("ipv"), get_preset("small"))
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
    with pytest.raises(ValueError, match="needs a pre-trained DRP model"):
        Finetuner.from_env("DRP/Reach-v0", pretrained=None, variant="drp")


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
