"""Gymnasium environments whose observations carry pixels and atomic-action tokens.

Importing the package registers every ``DRP/*`` id::

    import gymnasium as gym, drp_envs
    env = gym.make("DRP/WalkerRun-v0")
"""

from drp_envs.rendering import choose_gl_backend

choose_gl_backend()  # before anything imports mujoco

from drp_envs.registration import ENV_IDS, register_envs  # noqa: E402

register_envs()

__all__ = ["ENV_IDS", "register_envs"]
