"""Recurrent State-Space Model with discrete latents (DreamerV2), the core of Eq. 6 and Eq. 9.

z_t = (h_t, s_t): h_t the deterministic GRU state, s_t ``stoch`` one-hot categorical variables of
``classes`` classes each, sampled with straight-through gradients.

- prior      p(s_t | h_t),          h_t = GRU(h_{t-1}, [s_{t-1}, a_{t-1}])
- posterior  q(s_t | h_t, e_t),     e_t the image embedding of o_t

``action_dim`` may be 0 (action-free model, the IPV baseline); then actions may be passed as
``None``. ``is_first[t]`` resets the previous state to :meth:`RSSM.initial` and zeroes a_{t-1}.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drp_models.config import RSSMConfig


@dataclass
class RSSMState:
    """deter [..., D]; stoch [..., S*C] (flattened one-hot sample); logits [..., S, C]."""

    deter: Tensor
    stoch: Tensor
    logits: Tensor

    def index(self, idx: int | slice | tuple | Tensor) -> RSSMState:
        """Index the leading axes of every field, e.g. ``state.index((slice(None), t))``."""
        return RSSMState(self.deter[idx], self.stoch[idx], self.logits[idx])

    def detach(self) -> RSSMState:
        """The same state cut from the graph."""
        return RSSMState(self.deter.detach(), self.stoch.detach(), self.logits.detach())

    def to(self, device: torch.device | str) -> RSSMState:
        """The same state on ``device``."""
        return RSSMState(self.deter.to(device), self.stoch.to(device), self.logits.to(device))

    def reshape_lead(self, *shape: int) -> RSSMState:
        """Reshape the leading (non-feature) axes, e.g. [B, T] -> [B*T]."""
        s, c = self.logits.shape[-2:]
        return RSSMState(
            self.deter.reshape(*shape, self.deter.shape[-1]),
            self.stoch.reshape(*shape, self.stoch.shape[-1]),
            self.logits.reshape(*shape, s, c),
        )

    @staticmethod
    def stack(states: Sequence[RSSMState], dim: int = 1) -> RSSMState:
        """Stack states along a new leading axis ``dim`` (default: time, giving [B, T, ...])."""
        if not states:
            raise ValueError("RSSMState.stack needs at least one state")
        return RSSMState(
            torch.stack([s.deter for s in states], dim),
            torch.stack([s.stoch for s in states], dim),
            torch.stack([s.logits for s in states], dim),
        )

    @staticmethod
    def where(cond: Tensor, a: RSSMState, b: RSSMState) -> RSSMState:
        """Per-sample choice: ``a`` where ``cond`` [...] is true, else ``b``."""
        c = cond.bool()
        return RSSMState(
            torch.where(c[..., None], a.deter, b.deter),
            torch.where(c[..., None], a.stoch, b.stoch),
            torch.where(c[..., None, None], a.logits, b.logits),
        )


class LayerNormGRUCell(nn.Module):
    """DreamerV2 GRU cell: one Linear over [input, state], LayerNorm, update gate biased by -1."""

    def __init__(self, in_dim: int, size: int, norm: bool = True) -> None:
        super().__init__()
        self.size = size
        self.linear = nn.Linear(in_dim + size, 3 * size, bias=not norm)
        self.norm = nn.LayerNorm(3 * size) if norm else nn.Identity()

    def forward(self, x: Tensor, state: Tensor) -> Tensor:
        """One GRU step: returns the new state."""
        parts = self.norm(self.linear(torch.cat([x, state], -1)))
        reset, cand, update = parts.split(self.size, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * state


class _FilterLayers(NamedTuple):
    """The recurrent halves of the filter's layers: the weights that read s_{t-1} and h_t, and
    the layers after each first one."""

    w_stoch: Tensor
    img_rest: list[nn.Module]
    w_deter: Tensor
    obs_rest: list[nn.Module]


def _dense(in_dim: int, out_dim: int, norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(in_dim, out_dim, bias=not norm)]
    if norm:
        layers.append(nn.LayerNorm(out_dim))
    layers.append(nn.ELU())
    return nn.Sequential(*layers)


def _run(layers: list[nn.Module], x: Tensor) -> Tensor:
    for layer in layers:
        x = layer(x)
    return x


def categorical_kl(logits_p: Tensor, logits_q: Tensor) -> Tensor:
    """KL[p || q] of factorised categoricals [..., S, C], summed over the S variables."""
    logp = logits_p.log_softmax(-1)
    logq = logits_q.log_softmax(-1)
    return (logp.exp() * (logp - logq)).sum((-2, -1))


class RSSM(nn.Module):
    """DreamerV2 RSSM with LayerNorm GRU, discrete latents and KL balancing."""

    def __init__(self, cfg: RSSMConfig, embed_dim: int, action_dim: int) -> None:
        super().__init__()
        if embed_dim < 1 or action_dim < 0:
            raise ValueError(
                f"RSSM needs embed_dim >= 1 and action_dim >= 0, got {embed_dim}, {action_dim}"
            )
        self.cfg = cfg
        self.embed_dim, self.action_dim = embed_dim, action_dim
        norm = cfg.layer_norm
        self.img_in = _dense(cfg.stoch_dim + action_dim, cfg.hidden, norm)
        self.gru = LayerNormGRUCell(cfg.hidden, cfg.deter, norm)
        self.img_out = nn.Sequential(_dense(cfg.deter, cfg.hidden, norm),
                                     nn.Linear(cfg.hidden, cfg.stoch_dim))
        self.obs_out = nn.Sequential(_dense(cfg.deter + embed_dim, cfg.hidden, norm),
                                     nn.Linear(cfg.hidden, cfg.stoch_dim))

    @property
    def feature_dim(self) -> int:
        """Width of :meth:`feature`: deter + stoch * classes."""
        return self.cfg.deter + self.cfg.stoch_dim

    def _param(self) -> Tensor:
        return self.gru.linear.weight

    def initial(self, batch_size: int) -> RSSMState:
        """All-zero state (DreamerV2 "zeros" initial state) on the model's device."""
        p = self._param()
        c = self.cfg
        return RSSMState(
            torch.zeros(batch_size, c.deter, device=p.device, dtype=p.dtype),
            torch.zeros(batch_size, c.stoch_dim, device=p.device, dtype=p.dtype),
            torch.zeros(batch_size, c.stoch, c.classes, device=p.device, dtype=p.dtype),
        )

    def feature(self, state: RSSMState) -> Tensor:
        """Model feature cat(deter, stoch) [..., feature_dim]."""
        return torch.cat([state.deter, state.stoch], -1)

    def _logits(self, raw: Tensor) -> Tensor:
        logits = raw.reshape(*raw.shape[:-1], self.cfg.stoch, self.cfg.classes).float()
        if self.cfg.unimix > 0:
            probs = logits.softmax(-1)
            probs = (1.0 - self.cfg.unimix) * probs + self.cfg.unimix / self.cfg.classes
            logits = probs.log()
        return logits

    def _sample(self, logits: Tensor) -> Tensor:
        """Straight-through one-hot sample [..., S*C] from logits [..., S, C].

        The class is drawn by inverse CDF (one uniform per variable against the cumulative
        probabilities): the same distribution as ``torch.multinomial``, several times cheaper
        for the many small batches of a sequence loop."""
        probs = logits.softmax(-1)
        u = torch.rand(probs.shape[:-1], device=probs.device, dtype=probs.dtype)
        idx = (probs.detach().cumsum(-1) < u[..., None]).sum(-1).clamp(max=self.cfg.classes - 1)
        onehot = F.one_hot(idx, self.cfg.classes).to(probs.dtype)
        sample = onehot + probs - probs.detach()
        return sample.reshape(*logits.shape[:-2], self.cfg.stoch_dim)

    def _check_action(self, action: Tensor | None, lead: tuple[int, ...], ref: Tensor) -> Tensor:
        if action is None:
            if self.action_dim:
                raise ValueError(f"RSSM has action_dim={self.action_dim} but got action=None")
            return ref.new_zeros(*lead, 0)
        if action.shape[-1] != self.action_dim or tuple(action.shape[:-1]) != lead:
            raise ValueError(
                f"RSSM expects action [{', '.join(map(str, lead))}, {self.action_dim}], got "
                f"{tuple(action.shape)}"
            )
        return action.to(ref.dtype)

    # The filter, once: h_t = GRU(h_{t-1}, [s_{t-1}, a_{t-1}]) (``_transition``) and
    # q(s_t | h_t, e_t) (``_posterior``). The first layer of each is split into its input-side
    # half (a_{t-1} or e_t, ``_action_input`` / ``_embed_input``), which needs no recursion, so
    # that ``observe`` computes those halves for all steps at once and ``obs_step`` /
    # ``img_step`` for one: the same step either way. ``_layers`` takes the recurrent halves
    # once per call, not once per step.
    def _layers(self) -> _FilterLayers:
        return _FilterLayers(self.img_in[0].weight[:, :self.cfg.stoch_dim],
                             list(self.img_in)[1:],
                             self.obs_out[0][0].weight[:, :self.cfg.deter],
                             list(self.obs_out[0])[1:] + [self.obs_out[1]])

    def _action_input(self, act: Tensor) -> Tensor:
        img_in = self.img_in[0]
        return F.linear(act, img_in.weight[:, self.cfg.stoch_dim:], img_in.bias)

    def _embed_input(self, embed: Tensor) -> Tensor:
        obs_in = self.obs_out[0][0]
        return F.linear(embed, obs_in.weight[:, self.cfg.deter:], obs_in.bias)

    def _transition(self, layers: _FilterLayers, deter: Tensor, stoch: Tensor,
                    action_input: Tensor) -> Tensor:
        """h_t from h_{t-1}, s_{t-1} and the action's half of the first layer."""
        x = _run(layers.img_rest, F.linear(stoch, layers.w_stoch) + action_input)
        return self.gru(x, deter)

    def _posterior(self, layers: _FilterLayers, deter: Tensor, embed_input: Tensor
                   ) -> tuple[Tensor, Tensor]:
        """(sample, logits) of q(s_t | h_t, e_t) from h_t and the embedding's half."""
        x = _run(layers.obs_rest, F.linear(deter, layers.w_deter) + embed_input)
        logits = self._logits(x)
        return self._sample(logits).to(deter.dtype), logits

    def _prior(self, deter: Tensor) -> RSSMState:
        """p(s_t | h_t), sampled."""
        logits = self._logits(self.img_out(deter))
        return RSSMState(deter, self._sample(logits).to(deter.dtype), logits)

    def _check_embed(self, embed: Tensor) -> None:
        if embed.shape[-1] != self.embed_dim:
            raise ValueError(
                f"RSSM expects embed [..., {self.embed_dim}], got {tuple(embed.shape)}"
            )

    def img_step(self, prev: RSSMState, prev_action: Tensor | None) -> RSSMState:
        """Prior step p(z_t | z_{t-1}, a_{t-1})."""
        lead = tuple(prev.deter.shape[:-1])
        act = self._check_action(prev_action, lead, prev.deter)
        deter = self._transition(self._layers(), prev.deter, prev.stoch, self._action_input(act))
        return self._prior(deter)

    def obs_step(
        self,
        prev: RSSMState,
        prev_action: Tensor | None,
        embed: Tensor,
        is_first: Tensor | None = None,
    ) -> tuple[RSSMState, RSSMState]:
        """One filtering step: returns (posterior q(z_t | z_{t-1}, a_{t-1}, o_t), prior)."""
        lead = tuple(prev.deter.shape[:-1])
        act = self._check_action(prev_action, lead, prev.deter)
        self._check_embed(embed)
        deter, stoch = prev.deter, prev.stoch
        if is_first is not None:  # back to initial() (all zeros) where an episode starts
            keep = (~is_first.to(torch.bool).reshape(lead))[..., None].to(deter.dtype)
            deter, stoch, act = deter * keep, stoch * keep, act * keep.to(act.dtype)
        layers = self._layers()
        deter = self._transition(layers, deter, stoch, self._action_input(act))
        sample, logits = self._posterior(layers, deter, self._embed_input(embed.to(deter.dtype)))
        return RSSMState(deter, sample, logits), self._prior(deter)

    def observe(
        self,
        embed: Tensor,
        action: Tensor | None,
        is_first: Tensor,
        state: RSSMState | None = None,
    ) -> tuple[RSSMState, RSSMState]:
        """Filter a sequence. embed [B, T, E]; action [B, T, A] with action[:, t] = a_{t-1}
        (or None when action_dim == 0); is_first [B, T]. Returns (posterior, prior), [B, T, ...].

        The steps of :meth:`obs_step`, with the input-side halves of the first layers computed
        for all steps at once and the prior's head, which the recursion does not read, after
        the loop."""
        if embed.dim() != 3:
            raise ValueError(f"RSSM.observe expects embed [B, T, E], got {tuple(embed.shape)}")
        b, t = embed.shape[:2]
        if tuple(is_first.shape) != (b, t):
            raise ValueError(
                f"RSSM.observe expects is_first [{b}, {t}], got {tuple(is_first.shape)}"
            )
        if action is not None and (action.dim() != 3 or tuple(action.shape[:2]) != (b, t)):
            raise ValueError(
                f"RSSM.observe expects action [{b}, {t}, {self.action_dim}], got "
                f"{tuple(action.shape)}"
            )
        self._check_embed(embed)
        if state is None:
            state = self.initial(b)
        deter, stoch = state.deter, state.stoch
        dtype = deter.dtype
        keep = (~is_first.to(torch.bool))[..., None].to(dtype)  # [B, T, 1]
        action_input = self._action_input(self._check_action(action, (b, t), deter) * keep)
        embed_input = self._embed_input(embed.to(dtype))
        layers = self._layers()
        deters, stochs, logits = [], [], []
        for i in range(t):
            k = keep[:, i]
            deter = self._transition(layers, deter * k, stoch * k, action_input[:, i])
            stoch, post_logits = self._posterior(layers, deter, embed_input[:, i])
            deters.append(deter)
            stochs.append(stoch)
            logits.append(post_logits)
        deter_seq = torch.stack(deters, 1)
        post = RSSMState(deter_seq, torch.stack(stochs, 1), torch.stack(logits, 1))
        return post, self._prior(deter_seq)

    def imagine(self, state: RSSMState, actions: Tensor | None, horizon: int | None = None
                ) -> RSSMState:
        """Open-loop prior rollout from ``state`` [B, ...]. actions [B, H, A] (actions[:, i] is
        the action taken before step i), or None with ``horizon`` for an action-free model.
        Returns the H prior states [B, H, ...]."""
        if actions is None:
            if horizon is None:
                raise ValueError("RSSM.imagine needs actions or a horizon")
            steps = [None] * horizon
        else:
            steps = [actions[:, i] for i in range(actions.shape[1])]
        out = []
        for act in steps:
            state = self.img_step(state, act)
            out.append(state)
        if not out:
            raise ValueError("RSSM.imagine needs at least one step")
        return RSSMState.stack(out, 1)

    def kl_loss(
        self,
        post: RSSMState,
        prior: RSSMState,
        balance: float | None = None,
        free_nats: float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """DreamerV2 KL balancing with free nats (averaged): returns (loss, mean KL[post || prior]).

        loss = a * max(mean KL[sg(q) || p], free) + (1 - a) * max(mean KL[q || sg(p)], free),
        a = ``balance`` (0.8: the prior learns faster than the posterior is regularised).
        Defaults come from the config.
        """
        a = self.cfg.kl_balance if balance is None else balance
        free = self.cfg.free_nats if free_nats is None else free_nats
        kl_value = categorical_kl(post.logits, prior.logits).mean()
        lhs = categorical_kl(post.logits.detach(), prior.logits).mean()
        rhs = categorical_kl(post.logits, prior.logits.detach()).mean()
        if free > 0:
            lhs = lhs.clamp(min=free)
            rhs = rhs.clamp(min=free)
        return a * lhs + (1.0 - a) * rhs, kl_value
