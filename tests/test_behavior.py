"""Policy learning: lambda-returns (Eq. 10), actor/critic losses and gradient isolation."""

import dataclasses

import numpy as np
import pytest
import torch

from agents.model.behavior import ActorCritic, lambda_return
from agents.model.config import FinetuneConfig
from agents.model.variants import get_variant
from agents.model.world_model import WorldModel


def test_lambda_return_hand_computed():
    reward = torch.tensor([1.0, 2.0, 3.0])
    next_value = torch.tensor([10.0, 20.0, 30.0])  # v(s_{tau+1})
    out = lambda_return(reward, next_value, discount=0.5, lambda_=0.5)
    # V_2 = 3 + .5 * 30 = 18 (last step bootstraps v(s_{t+H+1}))
    # V_1 = 2 + .5 * (.5 * 20 + .5 * 18) = 11.5 ; V_0 = 1 + .5 * (.5 * 10 + .5 * 11.5) = 6.375
    torch.testing.assert_close(out, torch.tensor([6.375, 11.5, 18.0]))


def test_lambda_return_limits():
    reward = torch.tensor([[1.0], [2.0], [3.0]])
    value = torch.tensor([[10.0], [20.0], [30.0]])
    td = lambda_return(reward, value, 0.5, 0.0)  # lambda = 0: one-step targets
    torch.testing.assert_close(td, reward + 0.5 * value)
    mc = lambda_return(reward, value, 0.5, 1.0)  # lambda = 1: discounted sum + final bootstrap
    torch.testing.assert_close(mc[0], torch.tensor([1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 30]))
    with pytest.raises(ValueError):
        lambda_return(reward, value[:2], 0.5, 0.5)


def test_entropy_term_widens_the_actor_and_its_sign_matters():
    """With no reward and no value (zero heads), the actor loss is -eta * entropy only: steps
    on it make the policy wider (its log-prob of its own samples falls); with eta < 0 narrower.
    The mode is tanh(mean) and samples stay inside (-1, 1)."""
    for eta, wider in ((1.0, True), (-1.0, False)):
        cfg, wm, ac = _scratch_setup()
        ac.config = dataclasses.replace(cfg, return_norm=False)
        # FinetuneConfig refuses entropy < 0; the loss's sign is checked past that check
        object.__setattr__(ac.config, "entropy", eta)
        with torch.no_grad():
            for head in (wm.reward, ac.critic, ac.target_critic):
                head.net[-1].weight.zero_()
                head.net[-1].bias.zero_()
        start = wm.rssm.initial(32)
        feat = wm.rssm.feature(start)
        with torch.no_grad():
            before = float(-ac.actor(feat).log_prob(ac.actor(feat).sample()).mean())
        opt = torch.optim.Adam(ac.actor.parameters(), lr=1e-2)
        for _ in range(30):
            actor_loss, _, _ = ac.losses(wm, start)
            opt.zero_grad()
            actor_loss.backward(inputs=list(ac.actor.parameters()))
            opt.step()
        with torch.no_grad():
            after = float(-ac.actor(feat).log_prob(ac.actor(feat).sample()).mean())
        assert (after > before) == wider, (eta, before, after)
    dist = ac.actor(feat)
    a = dist.rsample()
    assert a.shape == (32, 2) and a.abs().max() < 1.0
    mean = ac.actor.net(feat).chunk(2, -1)[0]
    torch.testing.assert_close(ac.actor.mode(feat), torch.tanh(5.0 * torch.tanh(mean / 5.0)))


def _scratch_setup(seed=0):
    torch.manual_seed(seed)
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", entropy=0.0)
    wm = WorldModel(cfg, get_variant("scratch"), action_dim=2)
    ac = ActorCritic(wm.rssm.feature_dim, 2, cfg)
    return cfg, wm, ac


def _batch(b=2, t=4, a=2, seed=0):
    rng = np.random.default_rng(seed)
    first = np.zeros((b, t), bool)
    first[:, 0] = True
    return {"pixels": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
            "action": rng.uniform(-1, 1, (b, t, a)).astype(np.float32),
            "reward": rng.normal(size=(b, t)).astype(np.float32),
            "is_first": first, "is_terminal": np.zeros((b, t), bool)}


def test_actor_gradient_reaches_actor_only_through_dynamics():
    _, wm, ac = _scratch_setup()
    start = wm.rssm.initial(6)
    actor_loss, critic_loss, _ = ac.losses(wm, start)
    params = list(ac.actor.parameters())
    actor_loss.backward(inputs=params)
    # the actor reads detached features, so its gradient (entropy weight 0) can only come
    # through the action -> transition -> reward / target critic path
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in params)
    assert sum(float(p.grad.abs().sum()) for p in params) > 0
    assert all(p.grad is None for p in wm.parameters())
    assert all(p.grad is None for p in ac.critic.parameters())


def test_actor_gradient_is_zero_without_dynamics_dependence():
    # if neither the transition nor the reward/critic depended on the action, the actor
    # (with entropy 0) would get no gradient: zero out the action's input weights
    _, wm, ac = _scratch_setup()
    with torch.no_grad():
        first = wm.rssm.img_in[0]
        first.weight[:, wm.rssm.cfg.stoch_dim:] = 0.0  # action columns of the prior input
    actor_loss, _, _ = ac.losses(wm, wm.rssm.initial(4))
    params = list(ac.actor.parameters())
    actor_loss.backward(inputs=params)
    assert sum(float(p.grad.abs().sum()) for p in params) == 0.0


def test_train_steps_isolate_parameters():
    _, wm, ac = _scratch_setup()
    actor_before = [p.detach().clone() for p in ac.actor.parameters()]
    _, post = wm.train_step(_batch())
    assert all(torch.equal(a, p) for a, p in zip(actor_before, ac.actor.parameters(),
                                                 strict=True))
    wm_before = [p.detach().clone() for p in wm.parameters()]
    metrics = ac.train_step(wm, post)
    assert all(torch.equal(a, p) for a, p in zip(wm_before, wm.parameters(), strict=True))
    assert any(not torch.equal(a, p) for a, p in zip(actor_before, ac.actor.parameters(),
                                                     strict=True))
    assert np.isfinite(metrics["behavior/actor_loss"]) and np.isfinite(
        metrics["behavior/critic_loss"])


def test_imagine_fraction_starts_from_a_random_subset_of_the_states(monkeypatch):
    cfg, wm, ac = _scratch_setup()
    start = wm.rssm.initial(8)
    start.deter += torch.arange(8.0)[:, None]  # tell the states apart
    seen = []

    def imagine(world_model, state, horizon):
        seen.append(state.deter[:, 0].tolist())
        return original(world_model, state, horizon)

    original = ac.imagine
    monkeypatch.setattr(ac, "imagine", imagine)
    ac.train_step(wm, start)
    assert sorted(seen[-1]) == list(range(8))  # 1.0: every state
    cfg.imagine_fraction = 0.25
    for _ in range(6):
        ac.train_step(wm, start)
    assert all(len(rows) == 2 and len(set(rows)) == 2 for rows in seen[1:])
    assert len({tuple(sorted(rows)) for rows in seen[1:]}) > 1  # drawn anew each update
    with pytest.raises(ValueError, match="imagine_fraction"):
        FinetuneConfig(imagine_fraction=1.5)


def test_target_critic_copied_every_n_updates():
    cfg, wm, ac = _scratch_setup()
    ac.config.target_update_every = 2
    start = wm.rssm.initial(4)
    target0 = [p.clone() for p in ac.target_critic.parameters()]
    ac.train_step(wm, start)
    assert all(torch.equal(a, b) for a, b in zip(target0, ac.target_critic.parameters(),
                                                 strict=True))
    ac.train_step(wm, start)
    assert all(torch.equal(a, b) for a, b in zip(ac.critic.parameters(),
                                                 ac.target_critic.parameters(), strict=True))
