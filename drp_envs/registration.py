"""The ``DRP/*`` Gymnasium ids and their entry points."""

from __future__ import annotations

import gymnasium as gym

# id -> (entry point, fixed kwargs). Episode lengths are counted in agent steps.
DMCR_TASKS: dict[str, tuple[str, str]] = {
    "DRP/WalkerRun-v0": ("walker", "run"),
    "DRP/HopperStand-v0": ("hopper", "stand"),
    "DRP/CheetahRun-v0": ("cheetah", "run"),
}
METAWORLD_TASKS: dict[str, str] = {
    "DRP/DialTurn-v0": "dial-turn-v3",
    "DRP/DrawerOpen-v0": "drawer-open-v3",
    "DRP/LeverPull-v0": "lever-pull-v3",
    "DRP/ButtonPressTopdownWall-v0": "button-press-topdown-wall-v3",
    "DRP/Reach-v0": "reach-v3",
    "DRP/DoorLock-v0": "door-lock-v3",
}
ENV_IDS: tuple[str, ...] = tuple(DMCR_TASKS) + tuple(METAWORLD_TASKS)
# Any other task: gym.make("DRP/DMC-v0", domain="finger", task="spin") or
# gym.make("DRP/MetaWorld-v0", task="pick-place-v3").
GENERIC_IDS: tuple[str, ...] = ("DRP/DMC-v0", "DRP/MetaWorld-v0")

DMCR_EPISODE_STEPS = 500  # 1000 simulator steps at action repeat 2
METAWORLD_EPISODE_STEPS = 500


def register_envs() -> None:
    """Register every DRP id with Gymnasium (idempotent)."""
    for env_id, (domain, task) in DMCR_TASKS.items():
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point="drp_envs.dmc:DMCRemasteredEnv",
                kwargs={"domain": domain, "task": task},
                max_episode_steps=DMCR_EPISODE_STEPS,
            )
    for env_id, task in METAWORLD_TASKS.items():
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point="drp_envs.metaworld:MetaWorldEnv",
                kwargs={"task": task},
                max_episode_steps=METAWORLD_EPISODE_STEPS,
            )
    if "DRP/DMC-v0" not in gym.registry:
        gym.register(
            "DRP/DMC-v0",
            entry_point="drp_envs.dmc:DMCRemasteredEnv",
            max_episode_steps=DMCR_EPISODE_STEPS,
        )
    if "DRP/MetaWorld-v0" not in gym.registry:
        gym.register(
            "DRP/MetaWorld-v0",
            entry_point="drp_envs.metaworld:MetaWorldEnv",
            max_episode_steps=METAWORLD_EPISODE_STEPS,
        )
