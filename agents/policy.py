"""Acting with the fine-tuned agent: the actor's state between steps, and a policy for one env.

:meth:`agents.finetuner.Finetuner.act` filters one step (Algorithm 2 line 7) and picks the
action (line 8) for a batch of environments, advancing an :class:`ActorState`; the driver
(:mod:`agents.driver`) acts that way during training, and :class:`ActorPolicy` wraps it for one
environment (evaluation, ``drp eval``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from agents.world_model import FilterState

if TYPE_CHECKING:
    from agents.finetuner import Finetuner


@dataclass
class ActorState:
    """What the actor carries from one step of N environments to the next.

    filter: the recurrent state of the filter (line 7); prev_action: a_{t-1} float32 [N, A];
    is_first: bool [N], where the next observation starts an episode.
    """

    filter: FilterState
    prev_action: torch.Tensor
    is_first: torch.Tensor


class ActorPolicy:
    """The actor on one environment, recurrent state inside: ``policy(obs) -> action``; call
    ``reset()`` at each episode start. ``sample=False`` acts with the actor's mode."""

    def __init__(self, finetuner: Finetuner, sample: bool = False) -> None:
        self.ft, self.sample = finetuner, sample
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next observation is an episode start."""
        self.state = self.ft.initial_state(1)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        batched = {k: np.asarray(v)[None] for k, v in obs.items()}
        return self.ft.act(self.state, batched, sample=self.sample)[0]
