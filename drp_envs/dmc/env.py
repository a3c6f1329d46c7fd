"""The DMC Remastered Gymnasium environment: a :class:`DMCBackend` under the DRP contract."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from drp_envs.base import DRPEnv, check_render_mode
from drp_envs.dmc.backend import DEFAULT_ACTION_REPEAT, SIM_STEPS_PER_EPISODE, DMCBackend


class DMCRemasteredEnv(DRPEnv):
    """A dm_control suite task with DMCR visuals: pixels + atomic-action tokens.

    Any suite ``domain``/``task`` works (``dm_control.suite.ALL_TASKS``). Every reset redraws the
    factors in ``vary`` from the episode seed; ``info["visual"]`` holds the draws.

    Args:
        domain, task: the suite task, e.g. ``"walker"``, ``"run"``.
        num_points: K, atomic-action tokens per frame.
        patch_size: P, side of each flow patch.
        image_size: side of the square frames.
        render_mode: ``None`` or ``"rgb_array"``.
        vary: visual factors to redraw (``"default"``: all seven, Hopper's camera fixed; ``"all"``;
            ``None``; or an iterable of names from :data:`~drp_envs.dmc.FACTORS`).
        textures_dir: optional folder of png/jpg images for the background and floor.
        action_repeat: simulator steps per agent step (DMCR: 2).
        camera_id: camera to render from (default: the domain's tracking camera).
        sim_steps: simulator steps per episode (DMCR: 1000).
        foreground: mask source, ``"auto"`` / ``"depth"`` / ``"segmentation"`` (see
            :class:`~drp_envs.dmc.DMCBackend`).
        atomic_mode: ``"local"`` (K flow patches) or ``"global"`` (one token: the whole flow
            field, the paper's Global Flow ablation).
        atomic_source: ``"estimated"`` (default) or ``"simulator"`` (tokens from the
            simulator's exact flow: an upper-bound ablation, see :mod:`drp_envs.base`).

    Raises:
        ValueError: for an unknown domain/task (the message lists the valid ones) or factor.
    """

    def __init__(
        self,
        domain: str = "walker",
        task: str = "run",
        num_points: int = 16,
        patch_size: int = 16,
        image_size: int = 64,
        render_mode: str | None = None,
        vary: str | Iterable[str] | None = "default",
        textures_dir: str | Path | None = None,
        action_repeat: int = DEFAULT_ACTION_REPEAT,
        camera_id: int | None = None,
        sim_steps: int = SIM_STEPS_PER_EPISODE,
        foreground: str = "auto",
        atomic_mode: str = "local",
        atomic_source: str = "estimated",
    ) -> None:
        check_render_mode(render_mode)  # before building anything
        kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        backend = DMCBackend(
            domain,
            task,
            image_size=image_size,
            action_repeat=action_repeat,
            vary=vary,
            textures_dir=textures_dir,
            camera_id=camera_id,
            sim_steps=sim_steps,
            foreground=foreground,
        )
        super().__init__(
            backend,
            num_points=num_points,
            patch_size=patch_size,
            image_size=image_size,
            render_mode=render_mode,
            atomic_mode=atomic_mode,
            atomic_source=atomic_source,
        )
        self._init_kwargs = kwargs
