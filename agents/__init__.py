"""Dreamer-style fine-tuning on the pre-trained DRP models (Algorithm 2).

::

    from agents import Finetuner
    ft = Finetuner.from_env("DRP/WalkerRun-v0", pretrained="drp-small-sim", variant="drp")
    ft.train(steps=10_000)
    print(ft.evaluate(episodes=10))
"""

import drp_envs  # noqa: F401  (registers the DRP/* ids)
from agents.model.config import FinetuneConfig
from agents.model.variants import VARIANTS, Variant, get_variant
from agents.run.evaluation import random_policy, run_episodes
from agents.run.finetuner import Finetuner
from agents.run.policy import ActorPolicy, ActorState

__all__ = [
    "VARIANTS",
    "ActorPolicy",
    "ActorState",
    "FinetuneConfig",
    "Finetuner",
    "Variant",
    "get_variant",
    "random_policy",
    "run_episodes",
]
