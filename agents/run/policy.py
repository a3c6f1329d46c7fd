"""Acting with the fine-tuned agent: the actor's state between steps, what acts on a batch of
environments, and a policy for one env.

A :class:`BatchActor` (:class:`agents.run.finetuner.Finetuner`) filters one step (Algorithm 2
line 7) and picks the action (line 8) for a batch of environments, advancing an
:class:`ActorState`; the driver (:mod:`agents.run.driver`) acts that way during training, and
:class:`ActorPolicy` wraps it for one environment (evaluation, ``drp eval``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from agents.model.world_model import FilterState


@dataclass
class ActorState:
    """What the actor carries from one step of N environments to the next.

    filter: the recurrent state of the filter (line 7); prev_action: a_{t-1} float32 [N, A];
    is_first: bool [N], where the next observation starts an episode.
    """

    filter: FilterState
    prev_action: torch.Tensor
    is_first: torch.Tensor


class BatchActor(Protocol):
    """What acts on N environments at once: the actor's state before their first observation,
    and a_t for their observations (advancing that state in place)."""

    def initial_state(self, num_envs: int) -> ActorState: ...

    def act(self, state: ActorState, obs: dict[str, np.ndarray], sample: bool = False
            ) -> np.ndarray: ...


class ActorPolicy:
    """The actor on one environment, recurrent state inside: ``policy(obs) -> action``; call
    ``reset()`` at each episode start. ``sample=False`` acts with the actor's mode."""

    def __init__(self, actor: BatchActor, sample: bool = False) -> None:
        self.actor, self.sample = actor, sample
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next observation is an episode start."""
        self.state = self.actor.initial_state(1)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        batched = {k: np.asarray(v)[None] for k, v in obs.items()}
        return self.actor.act(self.state, batched, sample=self.sample)[0]
