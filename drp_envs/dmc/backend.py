"""A dm_control suite task as a DRP :class:`~drp_envs.base.SimBackend` with DMCR visuals.

The suite environment is loaded once; every reset redraws the visual factors in place
(:class:`~drp_envs.dmc.randomizer.VisualRandomizer`), reseeds the task's RNG and resets it.
Each agent step runs ``action_repeat`` simulator steps, sums their rewards and renders one
RGB frame plus a segmentation pass of the same scene for the foreground mask.

Rendering is done by :class:`FrameRenderer`, which keeps one ``MjvScene`` for the whole episode
(dm_control's ``physics.render`` allocates a new scene per call) and draws the RGB and
segmentation passes from a single scene update.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from dm_control import suite
from gymnasium import spaces

from drp_envs.dmc.randomizer import VisualRandomizer

SIM_STEPS_PER_EPISODE = 1000  # DMCR episodes: 1000 simulator steps (Sec. 10.2.1)
DEFAULT_ACTION_REPEAT = 2  # DMCR action repeat (Sec. 10.2.1): 500 agent steps per episode
# Camera that tracks the agent, per domain; 0 elsewhere (quadruped's 0 is a far global view).
DEFAULT_CAMERA: dict[str, int] = {"quadruped": 2}
MAX_SCENE_GEOMS = 2000  # extra room in the MjvScene beyond the model's own geoms


def check_task(domain: str, task: str) -> None:
    """Raise ``ValueError`` unless (domain, task) is a dm_control suite task."""
    if (domain, task) not in suite.ALL_TASKS:
        valid = ", ".join(f"{d}/{t}" for d, t in suite.ALL_TASKS)
        raise ValueError(f"unknown dm_control task {domain}/{task}; valid tasks: {valid}")


class FrameRenderer:
    """RGB frame and foreground mask from one camera, sharing one scene update per frame.

    Args:
        physics: dm_control physics (its GL and MuJoCo render contexts are used).
        size: side of the square frames.
        camera_id: the model camera to render from.
        foreground_geoms: geom ids counted as foreground.
        foreground_sites: site ids counted as foreground.
    """

    def __init__(
        self,
        physics: Any,
        size: int,
        camera_id: int,
        foreground_geoms: Iterable[int],
        foreground_sites: Iterable[int] = (),
    ) -> None:
        model = physics.model.ptr
        if not 0 <= camera_id < model.ncam:
            raise ValueError(f"camera_id must be in [0, {model.ncam}), got {camera_id}")
        off = model.vis.global_
        if size > min(off.offwidth, off.offheight):
            raise ValueError(
                f"image_size {size} exceeds the offscreen buffer {off.offwidth}x{off.offheight}"
            )
        self.physics = physics
        self.size = size
        self.scene = mujoco.MjvScene(model, maxgeom=model.ngeom + model.nsite + MAX_SCENE_GEOMS)
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = camera_id
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self._rgb = np.empty((size, size, 3), np.uint8)
        self._seg = np.empty((size, size, 3), np.uint8)
        self._fg_geoms = {int(g) for g in foreground_geoms}
        self._fg_sites = {int(s) for s in foreground_sites}
        with physics.contexts.gl.make_current() as ctx:
            ctx.call(
                mujoco.mjr_setBuffer,
                mujoco.mjtFramebuffer.mjFB_OFFSCREEN,
                physics.contexts.mujoco.ptr,
            )

    def _draw(self, segment: bool) -> None:
        context = self.physics.contexts.mujoco.ptr
        scene, flags = self.scene, self.scene.flags
        mujoco.mjr_render(self.rect, scene, context)
        mujoco.mjr_readPixels(self._rgb, None, self.rect, context)
        if segment:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
            try:
                mujoco.mjr_render(self.rect, scene, context)
                mujoco.mjr_readPixels(self._seg, None, self.rect, context)
            finally:
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
                flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0

    def _segment_ids(self) -> np.ndarray:
        """Scene-geom index + 1 of each pixel of the last segmentation pass (0: nothing)."""
        seg = self._seg.astype(np.int32)
        return np.flipud(seg[..., 0] | (seg[..., 1] << 8) | (seg[..., 2] << 16))

    def render(self, segment: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """(frame uint8 [S, S, 3], foreground bool [S, S] or None when ``segment`` is off)."""
        physics = self.physics
        mujoco.mjv_updateScene(
            physics.model.ptr,
            physics.data.ptr,
            self.option,
            self.perturb,
            self.camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self.scene,
        )
        with physics.contexts.gl.make_current() as ctx:
            ctx.call(self._draw, segment)
        frame = np.flipud(self._rgb).copy()
        if not segment:
            return frame, None
        lut = np.zeros(self.scene.ngeom + 1, bool)
        geom_type, site_type = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_SITE
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            if (g.objtype == geom_type and g.objid in self._fg_geoms) or (
                g.objtype == site_type and g.objid in self._fg_sites
            ):
                lut[g.segid + 1] = True
        ids = self._segment_ids()
        return frame, lut[np.clip(ids, 0, len(lut) - 1)]

    def segmentation(self) -> np.ndarray:
        """Model object id of each pixel of the last frame (-1: skybox/nothing): int32 [S, S].

        Ids are geom ids for geoms and site ids for sites (see ``objtypes`` of the scene).
        """
        lut = np.full(self.scene.ngeom + 1, -1, np.int32)
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            lut[g.segid + 1] = g.objid
        return lut[np.clip(self._segment_ids(), 0, len(lut) - 1)]


class DMCBackend:
    """A dm_control suite task with DMC Remastered visuals, as a DRP simulator backend.

    Args:
        domain: suite domain, e.g. ``"walker"``.
        task: suite task, e.g. ``"run"``.
        image_size: side of the square frames.
        action_repeat: simulator steps per agent step (rewards are summed over them).
        vary: visual factors redrawn at every reset (see
            :func:`~drp_envs.dmc.randomizer.parse_vary`); ``"default"`` is all seven, minus the
            camera for Hopper.
        textures_dir: optional folder of png/jpg images to use as background/floor textures.
        camera_id: camera to render from; by default the domain's tracking camera.
        sim_steps: simulator steps per episode (1000 in DMCR); the last agent step truncates.

    Raises:
        ValueError: for an unknown domain/task, factor, camera or a bad size/repeat.
    """

    def __init__(
        self,
        domain: str,
        task: str,
        image_size: int = 64,
        action_repeat: int = DEFAULT_ACTION_REPEAT,
        vary: str | Iterable[str] | None = "default",
        textures_dir: str | Path | None = None,
        camera_id: int | None = None,
        sim_steps: int = SIM_STEPS_PER_EPISODE,
    ) -> None:
        check_task(domain, task)
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        if sim_steps < action_repeat:
            raise ValueError(f"sim_steps must be >= action_repeat, got {sim_steps}")
        if image_size < 1:
            raise ValueError(f"image_size must be positive, got {image_size}")
        self.domain, self.task = domain, task
        self.action_repeat = int(action_repeat)
        self.image_size = int(image_size)
        self.env = suite.load(domain, task, task_kwargs={"random": 0})
        # No time limit inside dm_control (each task fixes its own, and dm_control would reset
        # itself after it): this backend counts agent steps and truncates itself.
        self.env._step_limit = float("inf")
        self.physics = self.env.physics
        quality = self.physics.model.vis.quality
        quality.shadowsize = 0  # before the first render: ~5x faster (facts.md)
        quality.offsamples = 0
        self.randomizer = VisualRandomizer(
            self.physics, vary=vary, textures_dir=textures_dir, domain=domain
        )
        self.camera_id = DEFAULT_CAMERA.get(domain, 0) if camera_id is None else int(camera_id)
        self.renderer = FrameRenderer(
            self.physics,
            self.image_size,
            self.camera_id,
            self.randomizer.foreground_geoms,
            self.randomizer.foreground_sites,
        )
        spec = self.env.action_spec()
        self.action_space = spaces.Box(
            low=np.asarray(spec.minimum, np.float32) * np.ones(spec.shape, np.float32),
            high=np.asarray(spec.maximum, np.float32) * np.ones(spec.shape, np.float32),
            dtype=np.float32,
        )
        self.control_timestep = float(self.env.control_timestep())
        self.render_fps = 1.0 / (self.control_timestep * self.action_repeat)
        self.episode_steps = int(sim_steps) // self.action_repeat
        self._steps = 0
        self._running = False
        self._closed = False

    @property
    def vary(self) -> tuple[str, ...]:
        """The factors redrawn at every reset."""
        return self.randomizer.vary

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """New episode from ``seed``: look, initial state and every later frame follow from it."""
        seed = int(seed)
        visual = self.randomizer.apply(seed)
        # dm_control tasks draw their initial state from task._random (a RandomState).
        self.env.task._random = np.random.RandomState(seed % 2**32)
        self.env.reset()
        self._steps = 0
        self._running = True
        frame, foreground = self.renderer.render()
        return frame, foreground, {"visual": visual}

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float, bool, bool, dict[str, Any]]:
        """Run ``action_repeat`` simulator steps; the reward is their sum."""
        if not self._running:
            raise RuntimeError("call reset() before step(), and again after an episode ends")
        reward, terminated = 0.0, False
        for _ in range(self.action_repeat):
            time_step = self.env.step(action)
            reward += float(time_step.reward or 0.0)
            if time_step.last():  # no time limit inside dm_control: the task terminated
                terminated = True
                break
        self._steps += 1
        truncated = not terminated and self._steps >= self.episode_steps
        self._running = not (terminated or truncated)
        frame, foreground = self.renderer.render()
        return frame, foreground, reward, terminated, truncated, {}

    def segmentation(self) -> np.ndarray:
        """Object id per pixel of the last frame (-1 where nothing is drawn): int32 [S, S]."""
        return self.renderer.segmentation()

    def close(self) -> None:
        """Release the dm_control environment and its render contexts."""
        self._running = False
        if not self._closed:
            self._closed = True
            self.physics.free()
