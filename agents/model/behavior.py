"""Policy learning in imagination (Section 8): rollouts, lambda-returns, critic and actor.

From posterior start states s_t of the ASDM the actor and the ASDM's transition imagine
{s_tau, a_tau, r_tau} for tau = t .. t+H (Section 8.1); the lambda-return (Eq. 10) bootstraps
with the target critic; the critic regresses it (Eq. 11); the actor maximises it plus entropy
(Eq. 12) by backpropagating through the dynamics (continuous actions).

Details:

- Actor: tanh-squashed Normal (mean 5 tanh(m/5) before the squash, std softplus + min_std); its
  entropy is the one-sample estimate -ln pi(a|s) of the sampled action. The actor reads the
  imagined feature detached (DreamerV2): its gradient flows only through the action into the
  transition, reward head and target critic.
- Gradient isolation: the actor loss is back-propagated with ``inputs=actor parameters``, so the
  world model's (and critic's) parameters receive no gradient from it; the critic loss sees
  detached states and targets. The world-model loss does not involve the actor at all.
- No termination in DMCR / Meta-World: the discount is the constant gamma.
- Target critic: a copy of the critic, refreshed every ``target_update_every`` updates.
- Return normalisation (``return_norm``, DreamerV3): the actor's lambda-returns are divided by
  max(1, S), S an EMA (decay 0.99) of the 5th-95th percentile range of the batch's returns, so
  that the entropy term of Eq. 12 keeps its weight whatever the reward scale. The critic still
  regresses the raw returns (Eq. 11). ``return_norm=False`` is Eq. 12 as written.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import Tensor, nn
from torch.distributions import Normal, TanhTransform, TransformedDistribution
from torch.nn import functional as F

from agents.model.config import FinetuneConfig
from drp_models.latent_dynamics import sample_rows
from drp_models.networks import MLP
from drp_models.optim import adam
from drp_models.rssm import RSSMState
from drp_models.runtime.device import autocast


def lambda_return(reward: Tensor, value: Tensor, discount: float | Tensor, lambda_: float
                  ) -> Tensor:
    """Eq. 10, time-major: ``reward[i]`` = r_tau and ``value[i]`` = v(s_{tau+1}) for
    tau = t + i, i = 0 .. H. Returns V^lambda_tau [H+1, ...]:

    V_tau = r_tau + gamma * ((1 - lambda) v(s_{tau+1}) + lambda V_{tau+1})   for tau < t+H,
    V_tau = r_tau + gamma * v(s_{tau+1})                                    for tau = t+H.
    """
    if reward.shape != value.shape:
        raise ValueError(f"reward {tuple(reward.shape)} and value {tuple(value.shape)} differ")
    if reward.shape[0] < 1:
        raise ValueError("lambda_return needs at least one step")
    gamma = torch.as_tensor(discount, dtype=reward.dtype, device=reward.device)
    gamma = gamma.expand_as(reward) if gamma.dim() else gamma.expand(reward.shape)
    last = reward[-1] + gamma[-1] * value[-1]
    out = [last]
    for i in range(reward.shape[0] - 2, -1, -1):
        last = reward[i] + gamma[i] * ((1.0 - lambda_) * value[i] + lambda_ * last)
        out.append(last)
    return torch.stack(out[::-1])


class ReturnNormalizer(nn.Module):
    """DreamerV3's return scale: max(limit, EMA of the low-high percentile range of returns).

    The EMAs are buffers (saved with the module); before the first update the scale is
    ``limit``, so returns smaller than that are never amplified."""

    def __init__(self, decay: float = 0.99, low: float = 0.05, high: float = 0.95,
                 limit: float = 1.0) -> None:
        super().__init__()
        if not 0.0 <= decay < 1.0 or not 0.0 <= low < high <= 1.0 or limit <= 0:
            raise ValueError(f"ReturnNormalizer needs 0 <= decay < 1, 0 <= low < high <= 1, "
                             f"limit > 0; got {decay}, {low}, {high}, {limit}")
        self.decay, self.low_q, self.high_q, self.limit = decay, low, high, limit
        self.register_buffer("low", torch.zeros(()))
        self.register_buffer("high", torch.zeros(()))

    @torch.no_grad()
    def update(self, returns: Tensor) -> Tensor:
        """Fold a batch of returns into the EMAs; returns the new scale (a 0-dim tensor)."""
        flat = returns.detach().float().flatten()
        q = torch.quantile(flat, torch.tensor([self.low_q, self.high_q], device=flat.device))
        self.low.mul_(self.decay).add_((1.0 - self.decay) * q[0])
        self.high.mul_(self.decay).add_((1.0 - self.decay) * q[1])
        return self.scale()

    def scale(self) -> Tensor:
        """max(limit, high - low)."""
        return torch.clamp(self.high - self.low, min=self.limit)


class ActorNetwork(nn.Module):
    """The actor network pi_psi(a | s): a tanh-squashed diagonal Normal over [-1, 1]^A."""

    def __init__(self, feature_dim: int, action_dim: int, units: int, layers: int,
                 init_std: float = 1.0, min_std: float = 0.1) -> None:
        super().__init__()
        self.net = MLP(feature_dim, 2 * action_dim, units, layers)
        self.action_dim, self.min_std = action_dim, min_std
        self._std_shift = math.log(math.expm1(max(init_std - min_std, 1e-3)))

    def forward(self, feat: Tensor) -> TransformedDistribution:
        """The action distribution at ``feat`` [..., F] (batch shape [...], event [A])."""
        mean, std = self.net(feat).float().chunk(2, -1)
        mean = 5.0 * torch.tanh(mean / 5.0)
        std = F.softplus(std + self._std_shift) + self.min_std
        base = torch.distributions.Independent(Normal(mean, std), 1)
        return TransformedDistribution(base, [TanhTransform(cache_size=1)])

    def mode(self, feat: Tensor) -> Tensor:
        """The deterministic action tanh(mean) used for evaluation."""
        mean = self.net(feat).float().chunk(2, -1)[0]
        return torch.tanh(5.0 * torch.tanh(mean / 5.0))


class ActorCritic(nn.Module):
    """Actor, critic and target critic with their optimizers; :meth:`train_step` runs Eq. 10-12.

    Args:
        feature_dim: width of the ASDM feature.
        action_dim: size of the real action.
        config: the fine-tuning config (horizon, discount, lambda_, entropy, lrs, sizes).
    """

    def __init__(self, feature_dim: int, action_dim: int, config: FinetuneConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = ActorNetwork(feature_dim, action_dim, config.actor_units,
                                  config.actor_layers, config.actor_init_std,
                                  config.actor_min_std)
        self.critic = MLP(feature_dim, 1, config.critic_units, config.critic_layers)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.return_norm = ReturnNormalizer(config.return_norm_decay, config.return_norm_low,
                                            config.return_norm_high, config.return_norm_limit)
        self.actor_opt = adam(self.actor.parameters(), config.actor_lr, config.adam_eps,
                              config.performance.fused_adam)
        self.critic_opt = adam(self.critic.parameters(), config.critic_lr, config.adam_eps,
                               config.performance.fused_adam)
        self.updates = 0

    def imagine(self, world_model: nn.Module, start: RSSMState, horizon: int
                ) -> tuple[Tensor, Tensor]:
        """Roll the actor through the ASDM transition from ``start`` [N] (Section 8.1).

        Returns features [H+2, N, F] of s_t .. s_{t+H+1} and the entropy estimates [H+1, N] of
        pi(. | s_tau) for tau = t .. t+H."""
        rssm = world_model.rssm
        state = start
        feats = [rssm.feature(state)]
        entropies = []
        for _ in range(horizon + 1):
            dist = self.actor(feats[-1].detach())
            action = dist.rsample()
            entropies.append(-dist.log_prob(action))
            state = rssm.img_step(state, action)
            feats.append(rssm.feature(state))
        return torch.stack(feats), torch.stack(entropies)

    def losses(self, world_model: nn.Module, start: RSSMState) -> tuple[Tensor, Tensor, dict]:
        """(actor loss Eq. 12, critic loss Eq. 11, metrics) of one imagination batch."""
        cfg = self.config
        feats, entropy = self.imagine(world_model, start, cfg.horizon)
        reward = world_model.reward(feats[:-1]).squeeze(-1).float()  # r_tau, tau = t .. t+H
        next_value = self.target_critic(feats[1:]).squeeze(-1).float()  # v(s_{tau+1})
        returns = lambda_return(reward, next_value, cfg.discount, cfg.lambda_)  # Eq. 10
        scale = self.return_norm.update(returns) if cfg.return_norm else torch.ones(())
        actor_loss = (-returns / scale - cfg.entropy * entropy).sum(0).mean()  # Eq. 12
        value = self.critic(feats[:-1].detach()).squeeze(-1).float()
        critic_loss = (0.5 * (value - returns.detach()) ** 2).sum(0).mean()  # Eq. 11
        metrics = {
            "behavior/actor_loss": float(actor_loss.detach()),
            "behavior/critic_loss": float(critic_loss.detach()),
            "behavior/return": float(returns.detach().mean()),
            "behavior/imag_reward": float(reward.detach().mean()),
            "behavior/entropy": float(entropy.detach().mean()),
            "behavior/value": float(value.detach().mean()),
            "behavior/return_scale": float(scale),
        }
        return actor_loss, critic_loss, metrics

    def train_step(self, world_model: nn.Module, start: RSSMState) -> dict[str, float]:
        """Imagine from the posterior ``start`` [B, T] (flattened; ``imagine_fraction`` of its
        states, drawn at random, when that is below 1) and update critic and actor.

        Under bf16 autocast on CUDA (``performance.amp``) and on CPUs with native bf16
        (``performance.cpu_bf16``)."""
        cfg = self.config
        flat = start.detach().reshape_lead(-1)
        device = flat.deter.device
        rows = sample_rows(flat.deter.shape[0], cfg.imagine_fraction, None, device)
        if rows is not None:  # imagination from a random subset of the starts
            flat = flat.index(rows)
        with autocast(device, cpu=cfg.performance.cpu_bf16, enabled=cfg.performance.amp):
            actor_loss, critic_loss, metrics = self.losses(world_model, flat)
        actor_params = list(self.actor.parameters())
        critic_params = list(self.critic.parameters())
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward(inputs=actor_params)  # world model and critic get no gradient
        metrics["grad_norm/actor"] = float(nn.utils.clip_grad_norm_(actor_params, cfg.grad_clip))
        self.actor_opt.step()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward(inputs=critic_params)
        metrics["grad_norm/critic"] = float(nn.utils.clip_grad_norm_(critic_params, cfg.grad_clip))
        self.critic_opt.step()
        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            self.update_target()
        return metrics

    def update_target(self) -> None:
        """Copy the critic into the target critic."""
        self.target_critic.load_state_dict(self.critic.state_dict())

    def state_dict_all(self) -> dict:
        """Weights, optimizer states and the update counter."""
        return {"model": self.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "updates": self.updates}

    def load_state_dict_all(self, state: dict) -> None:
        """Inverse of :meth:`state_dict_all`."""
        self.load_state_dict(state["model"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])
