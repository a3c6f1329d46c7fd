"""Meta-World v3 tasks as DRP environments (pixels + atomic-action tokens).

The six tasks of the paper are registered as ``DRP/DialTurn-v0``, ``DRP/DrawerOpen-v0``,
``DRP/LeverPull-v0``, ``DRP/ButtonPressTopdownWall-v0``, ``DRP/Reach-v0`` and ``DRP/DoorLock-v0``.
Any other v3 task is one constructor call away::

    from drp_envs.metaworld import MetaWorldEnv, metaworld_task_names
    env = MetaWorldEnv(task="pick-place-v3")   # any name in metaworld_task_names()
    env = gymnasium.wrappers.TimeLimit(env, 500)  # as the registered ids do
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from drp_envs.metaworld.backend import MetaWorldBackend, metaworld_task_names

if TYPE_CHECKING:
    from drp_envs.metaworld.env import MetaWorldEnv

__all__ = ["MetaWorldBackend", "MetaWorldEnv", "metaworld_task_names"]


def __getattr__(name: str) -> Any:
    # The env pulls in the atomic-action extractor (OpenCV); the backend alone does not need it.
    if name == "MetaWorldEnv":
        from drp_envs.metaworld.env import MetaWorldEnv

        return MetaWorldEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
