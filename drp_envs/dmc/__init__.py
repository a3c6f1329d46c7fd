"""DeepMind Control Remastered: dm_control suite tasks whose seven visual factors are redrawn at
every reset, with pixels and atomic-action tokens (``DRP/WalkerRun-v0`` and friends).

:class:`DMCBackend` and :class:`VisualRandomizer` need only dm_control; ``DMCRemasteredEnv``
(the Gymnasium env) is imported on first use, since it pulls in the atomic-action extractor.
"""

from typing import Any

from drp_envs.dmc.backend import DMCBackend, FrameRenderer
from drp_envs.dmc.randomizer import FACTORS, VisualRandomizer, parse_vary

__all__ = [
    "DMCBackend",
    "DMCRemasteredEnv",
    "FACTORS",
    "FrameRenderer",
    "VisualRandomizer",
    "parse_vary",
]


def __getattr__(name: str) -> Any:
    if name == "DMCRemasteredEnv":
        from drp_envs.dmc.env import DMCRemasteredEnv

        return DMCRemasteredEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
