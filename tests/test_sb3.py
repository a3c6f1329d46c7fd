"""DRPFeaturesExtractor: output shape, frozen weights, and a few SAC steps on a real DRP env."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

import drp_envs  # noqa: F401  (registers the DRP/* ids)
from agents.apps.sb3 import DRPFeaturesExtractor
from drp_models.config import get_preset


@pytest.fixture(scope="module")
def env():
    env = gym.make("DRP/Reach-v0")
    yield env
    env.close()


def test_output_shape_channels_last_and_first(env, small_pretrained):
    cfg = get_preset("small")
    extractor = DRPFeaturesExtractor(env.observation_space, small_pretrained)
    assert extractor.features_dim == 32 * cfg.image.cnn_depth + cfg.dae.dim
    obs, _ = env.reset(seed=0)
    for _ in range(2):
        obs, *_ = env.step(env.action_space.sample())
    batch = {k: torch.as_tensor(np.stack([v, v])) for k, v in obs.items()}
    batch["pixels"] = batch["pixels"].float() / 255.0  # what SB3's preprocessing hands over
    out = extractor(batch)
    assert out.shape == (2, extractor.features_dim) and torch.isfinite(out).all()
    transposed = dict(batch, pixels=batch["pixels"].permute(0, 3, 1, 2))
    torch.testing.assert_close(extractor(transposed), out)
    with pytest.raises(ValueError, match="atomic"):
        DRPFeaturesExtractor(gym.spaces.Dict({"pixels": env.observation_space["pixels"]}),
                             small_pretrained)


def test_sac_trains_a_few_steps_with_frozen_extractor(env, small_pretrained):
    model = SAC(
        "MultiInputPolicy",
        env,
        buffer_size=32,
        learning_starts=8,
        batch_size=4,
        train_freq=1,
        gradient_steps=1,
        seed=0,
        device="cpu",
        policy_kwargs=dict(
            features_extractor_class=DRPFeaturesExtractor,
            features_extractor_kwargs=dict(pretrained=small_pretrained),
            net_arch=[32, 32],
        ),
    )
    frozen = {k: v.clone() for k, v in model.actor.features_extractor.state_dict().items()}
    head = [p.clone() for p in model.actor.mu.parameters()]
    model.learn(total_timesteps=14)
    assert model.num_timesteps == 14
    after = model.actor.features_extractor.state_dict()
    assert all(torch.equal(frozen[k], after[k]) for k in frozen)  # pre-trained parts unchanged
    assert any(not torch.equal(a, b) for a, b in zip(head, model.actor.mu.parameters(),
                                                       strict=True))  # the SAC head learned
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
