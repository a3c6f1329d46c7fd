"""A dm_control suite task as a DRP :class:`~drp_envs.base.SimBackend` with DMCR visuals.

The suite environment is loaded once; every reset redraws the visual factors in place
(:class:`~drp_envs.dmc.randomizer.VisualRandomizer`), reseeds the task's RNG and resets it.
Each agent step runs ``action_repeat`` simulator steps, sums their rewards and renders one
RGB frame and the foreground mask (the agent's and target objects' pixels).

Rendering is done by :class:`FrameRenderer`, which keeps one ``MjvScene`` for the whole episode
(dm_control's ``physics.render`` allocates a new scene per call). The mask comes either from a
segmentation pass of the same scene update (any domain), or, where the only static geoms are
planes (walker, hopper, cheetah, humanoid, ...), from the RGB pass's depth buffer compared with
the analytic depth of the floor planes (:class:`PlaneDepthMask`): no second pass. The two masks
agree up to grazing foot-floor contacts (tests/test_dmc.py checks it; docs/costs.md has the
count).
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
from drp_envs.ground_truth import BodyPoses, CameraView, SceneGeometry
from drp_envs.image_size import check_image_size
from drp_envs.processes import claim_gl
from drp_envs.rendering import renders_through_dm_control

SIM_STEPS_PER_EPISODE = 1000  # DMCR episodes: 1000 simulator steps (Sec. 10.2.1)
DEFAULT_ACTION_REPEAT = 2  # DMCR action repeat (Sec. 10.2.1): 500 agent steps per episode
# Camera that tracks the agent, per domain; 0 elsewhere (quadruped's 0 is a far global view).
DEFAULT_CAMERA: dict[str, int] = {"quadruped": 2}
MAX_SCENE_GEOMS = 2000  # extra room in the MjvScene beyond the model's own geoms
DEPTH_TOLERANCE = 1e-3  # relative depth margin: nearer than a plane by this is in front of it
# Planes are widened by this fraction of the depth, so that a pixel the rasteriser gives to the
# plane's edge is not foreground (nothing lies behind a floor's edge, so widening is safe).
PLANE_EDGE_MARGIN = 0.05
SKY_DEPTH = 0.3  # fraction of the far plane beyond which a pixel is skybox (drawn at ~0.6-0.8)
FOREGROUND_MODES = ("auto", "segmentation", "depth")
VISIBLE_GROUPS = 3  # MjvOption shows geom and site groups 0-2 by default


def check_task(domain: str, task: str) -> None:
    """Raise ``ValueError`` unless (domain, task) is a dm_control suite task."""
    if (domain, task) not in suite.ALL_TASKS:
        valid = ", ".join(f"{d}/{t}" for d, t in suite.ALL_TASKS)
        raise ValueError(f"unknown dm_control task {domain}/{task}; valid tasks: {valid}")


def _visible(group: int, alpha: float) -> bool:
    return group < VISIBLE_GROUPS and alpha > 0


def depth_mask_applies(model: mujoco.MjModel, randomizer: VisualRandomizer) -> bool:
    """Whether depth against the floor planes separates exactly the foreground of this scene.

    True when every visible static world geom is a plane and every visible site is a target
    site: then all that is drawn, apart from the skybox and the planes, is foreground.
    """
    parts = randomizer.parts
    if any(_visible(model.geom_group[g], model.geom_rgba[g, 3]) for g in parts.scenery_geoms):
        return False
    targets = set(parts.target_sites)
    return not any(
        _visible(model.site_group[s], model.site_rgba[s, 3]) and s not in targets
        for s in range(model.nsite)
    )


class PlaneDepthMask:
    """Foreground from the RGB pass's depth buffer, for scenes whose only static geoms are planes.

    Where everything drawn that is not the skybox or a floor plane is foreground (walker, hopper,
    cheetah, humanoid, ...), the mask needs no segmentation pass: each pixel's depth is compared
    with the analytic depth of the floor planes along that pixel's ray. A pixel is foreground when
    something was drawn nearer than both the planes and the skybox.

    Args:
        physics: dm_control physics.
        size: side of the square frames.
        camera_id: the camera rendered from.
        planes: geom ids of the static planes (floor, and walls where a domain has plane walls).
    """

    def __init__(self, physics: Any, size: int, camera_id: int, planes: Iterable[int]) -> None:
        self.physics, self.size, self.camera_id = physics, size, camera_id
        self.planes = np.array(sorted(int(g) for g in planes), np.int64)
        model = physics.model.ptr
        extent = float(model.stat.extent)
        self.near = float(model.vis.map.znear) * extent
        self.far = float(model.vis.map.zfar) * extent
        self._fovy = np.nan
        self._rays = np.zeros((size * size, 3), np.float32)

    def _camera_rays(self) -> np.ndarray:
        """Per-pixel ray directions in the camera frame, scaled to unit depth (z = -1)."""
        fovy = float(self.physics.model.ptr.cam_fovy[self.camera_id])
        if fovy != self._fovy:  # the camera factor changes the field of view at reset
            s = self.size
            focal = 0.5 * s / np.tan(np.deg2rad(fovy) / 2.0)
            centres = np.arange(s) + 0.5 - s / 2.0
            x = np.broadcast_to(centres[None, :] / focal, (s, s))
            y = np.broadcast_to(-centres[:, None] / focal, (s, s))  # image rows run downwards
            self._rays = np.stack([x, y, -np.ones((s, s))], -1).reshape(-1, 3).astype(np.float32)
            self._fovy = fovy
        return self._rays

    def plane_depth(self) -> np.ndarray:
        """Depth (along the view axis) of the nearest static plane at each pixel; inf if none."""
        data, model = self.physics.data.ptr, self.physics.model.ptr
        origin = data.cam_xpos[self.camera_id]
        rotation = data.cam_xmat[self.camera_id].reshape(3, 3)
        camera_rays = self._camera_rays()
        depth = np.full(len(camera_rays), np.inf, np.float32)
        for g in self.planes:
            frame = data.geom_xmat[g].reshape(3, 3)
            centre = data.geom_xpos[g]
            # The camera-frame rays in the plane's frame: the columns are its (x, y, normal) axes.
            rays = camera_rays @ (rotation.T @ frame).astype(np.float32)
            offset = (origin - centre) @ frame  # the camera in the plane's frame
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.float32(-offset[2]) / rays[:, 2]
            hit = (t > 0) & np.isfinite(t)
            for axis in (0, 1):
                half = float(model.geom_size[g, axis])
                if half > 0:  # a plane of size 0 is infinite along that axis
                    local = np.float32(offset[axis]) + t * rays[:, axis]
                    hit &= np.abs(local) <= half + PLANE_EDGE_MARGIN * t
            np.minimum(depth, np.where(hit, t, np.float32(np.inf)), out=depth)
        return depth.reshape(self.size, self.size)

    def mask(self, depth_buffer: np.ndarray) -> np.ndarray:
        """Foreground bool [S, S] from the (bottom-up) depth buffer of the RGB pass."""
        z = np.flipud(depth_buffer)
        linear = np.float32(self.near) / (1.0 - z * np.float32(1.0 - self.near / self.far))
        limit = np.minimum(
            self.plane_depth() * np.float32(1.0 - DEPTH_TOLERANCE), np.float32(SKY_DEPTH * self.far)
        )
        return linear < limit


class FrameRenderer:
    """RGB frame and foreground mask from one camera, sharing one scene update per frame.

    The mask comes from a segmentation pass of the same scene (drawn beside the RGB pass and read
    back with it), or, given ``depth_mask``, from the RGB pass's own depth buffer (no second pass).

    Args:
        physics: dm_control physics (its GL and MuJoCo render contexts are used).
        size: side of the square frames.
        camera_id: the model camera to render from.
        foreground_geoms: geom ids counted as foreground (segmentation pass).
        foreground_sites: site ids counted as foreground (segmentation pass).
        depth_mask: derive the mask from depth instead of a segmentation pass.
    """

    def __init__(
        self,
        physics: Any,
        size: int,
        camera_id: int,
        foreground_geoms: Iterable[int],
        foreground_sites: Iterable[int] = (),
        depth_mask: PlaneDepthMask | None = None,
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
        self.depth_mask = depth_mask
        self.scene = mujoco.MjvScene(model, maxgeom=model.ngeom + model.nsite + MAX_SCENE_GEOMS)
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = camera_id
        self.rect = mujoco.MjrRect(0, 0, size, size)
        # The segmentation pass is drawn beside the RGB one and both are read back at once (one
        # GPU sync instead of two) when the offscreen buffer is wide enough.
        self.side_by_side = 2 * size <= off.offwidth
        self._seg_rect = mujoco.MjrRect(size, 0, size, size) if self.side_by_side else self.rect
        self._both_rect = mujoco.MjrRect(0, 0, 2 * size, size)
        self._both = np.empty((size, 2 * size, 3), np.uint8)
        self._rgb = np.empty((size, size, 3), np.uint8)
        self._seg = np.empty((size, size, 3), np.uint8)
        self._depth = np.empty((size, size), np.float32)
        self._fg_geoms = {int(g) for g in foreground_geoms}
        self._fg_sites = {int(s) for s in foreground_sites}
        # The GL context is made at the first render, in the process that renders: a vector
        # env's parent builds an env only to read its spaces, and a GL context it held would
        # hang the workers it forks.
        self._buffer_set = False

    def _draw(self, rgb: bool, depth: bool, segment: bool) -> None:
        context = self.physics.contexts.mujoco.ptr
        scene, flags = self.scene, self.scene.flags
        together = rgb and segment and self.side_by_side
        if rgb:
            mujoco.mjr_render(self.rect, scene, context)
            if not together:
                mujoco.mjr_readPixels(self._rgb, self._depth if depth else None, self.rect, context)
        if not segment:
            return
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self._seg_rect if together else self.rect, scene, context)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        if together:
            mujoco.mjr_readPixels(self._both, None, self._both_rect, context)
            self._rgb[...] = self._both[:, : self.size]
            self._seg[...] = self._both[:, self.size :]
        else:
            mujoco.mjr_readPixels(self._seg, self._depth if depth else None, self.rect, context)

    def _pass(self, rgb: bool, depth: bool, segment: bool) -> None:
        claim_gl()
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
            if not self._buffer_set:
                ctx.call(
                    mujoco.mjr_setBuffer,
                    mujoco.mjtFramebuffer.mjFB_OFFSCREEN,
                    physics.contexts.mujoco.ptr,
                )
                self._buffer_set = True
            ctx.call(self._draw, rgb, depth, segment)

    def _segment_ids(self) -> np.ndarray:
        """Scene-geom index + 1 of each pixel of the last segmentation pass (0: nothing)."""
        seg = self._seg.astype(np.int32)
        return np.flipud(seg[..., 0] | (seg[..., 1] << 8) | (seg[..., 2] << 16))

    def _segment_mask(self) -> np.ndarray:
        lut = np.zeros(self.scene.ngeom + 1, bool)
        obj = mujoco.mjtObj
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            if (
                (g.objtype == obj.mjOBJ_GEOM and g.objid in self._fg_geoms)
                or (g.objtype == obj.mjOBJ_SITE and g.objid in self._fg_sites)
                or g.objtype == obj.mjOBJ_SKIN  # skins (the dog's) cover the agent's bodies
            ):
                lut[g.segid + 1] = True
        return lut[np.clip(self._segment_ids(), 0, len(lut) - 1)]

    def render(self, foreground: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """(frame uint8 [S, S, 3], foreground bool [S, S], or None when ``foreground`` is off)."""
        by_depth = foreground and self.depth_mask is not None
        self._pass(rgb=True, depth=by_depth, segment=foreground and not by_depth)
        frame = np.flipud(self._rgb).copy()
        if not foreground:
            return frame, None
        if by_depth:
            return frame, self.depth_mask.mask(self._depth)
        return frame, self._segment_mask()

    def segmentation_mask(self) -> np.ndarray:
        """The foreground of the current state by a segmentation pass, whatever the mode."""
        self._pass(rgb=False, depth=False, segment=True)
        return self._segment_mask()

    def segmentation(self) -> np.ndarray:
        """Model object id of each pixel of the current state (-1: skybox/nothing): int32 [S, S].

        A fresh segmentation pass; ids are geom ids for geoms and site ids for sites.
        """
        self._pass(rgb=False, depth=False, segment=True)
        lut = np.full(self.scene.ngeom + 1, -1, np.int32)
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            lut[g.segid + 1] = g.objid
        return lut[np.clip(self._segment_ids(), 0, len(lut) - 1)]


    def geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geom id, body id (-1: none, sky or a skin) and linear depth (metres, inf where no
        body) per pixel of the current state, from a fresh segmentation pass: int32, int32,
        float32 [S, S]."""
        self._pass(rgb=False, depth=True, segment=True)
        model = self.physics.model.ptr
        geom_lut = np.full(self.scene.ngeom + 1, -1, np.int32)
        body_lut = np.full(self.scene.ngeom + 1, -1, np.int32)
        obj = mujoco.mjtObj
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            if g.objtype == obj.mjOBJ_GEOM:
                geom_lut[g.segid + 1] = g.objid
                body_lut[g.segid + 1] = model.geom_bodyid[g.objid]
            elif g.objtype == obj.mjOBJ_SITE:
                body_lut[g.segid + 1] = model.site_bodyid[g.objid]
        ids = np.clip(self._segment_ids(), 0, len(geom_lut) - 1)
        extent = float(model.stat.extent)
        near, far = float(model.vis.map.znear) * extent, float(model.vis.map.zfar) * extent
        z = np.flipud(self._depth)
        depth = np.float32(near) / (1.0 - z * np.float32(1.0 - near / far))
        bodies = body_lut[ids]
        return geom_lut[ids], bodies, np.where(bodies >= 0, depth, np.float32(np.inf))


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
        foreground: how the mask is made: ``"segmentation"`` (a second, segmentation pass of the
            scene), ``"depth"`` (the RGB pass's depth against the floor planes: no second pass;
            only for scenes whose visible static geoms are all planes) or ``"auto"`` (depth
            where the scene allows it, else segmentation).

    Raises:
        ValueError: for an unknown domain/task, factor, camera, foreground mode, or a bad
            size/repeat.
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
        foreground: str = "auto",
    ) -> None:
        check_task(domain, task)
        if foreground not in FOREGROUND_MODES:
            raise ValueError(f"foreground must be one of {FOREGROUND_MODES}, got {foreground!r}")
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        if sim_steps < action_repeat:
            raise ValueError(f"sim_steps must be >= action_repeat, got {sim_steps}")
        check_image_size(image_size)
        self.domain, self.task = domain, task
        self.action_repeat = int(action_repeat)
        self.image_size = int(image_size)
        self.env = suite.load(domain, task, task_kwargs={"random": 0})
        # No time limit inside dm_control (each task fixes its own, and dm_control would reset
        # itself after it): this backend counts agent steps and truncates itself.
        self.env._step_limit = float("inf")
        self.physics = self.env.physics
        quality = self.physics.model.vis.quality
        quality.shadowsize = 0  # before the first render (its cost: docs/costs.md)
        quality.offsamples = 0
        self.randomizer = VisualRandomizer(
            self.physics, vary=vary, textures_dir=textures_dir, domain=domain
        )
        self.camera_id = DEFAULT_CAMERA.get(domain, 0) if camera_id is None else int(camera_id)
        depth_ok = depth_mask_applies(self.physics.model.ptr, self.randomizer)
        if foreground == "depth" and not depth_ok:
            raise ValueError(
                f"foreground='depth' needs a scene whose visible static geoms are planes and "
                f"whose visible sites are targets; {domain}/{task} is not: use 'segmentation'"
            )
        self.foreground_mode = (
            "depth"
            if foreground == "depth" or (foreground == "auto" and depth_ok)
            else "segmentation"
        )
        depth_mask = None
        if self.foreground_mode == "depth":
            depth_mask = PlaneDepthMask(
                self.physics, self.image_size, self.camera_id, self.randomizer.parts.floor_geoms
            )
        self.renderer = FrameRenderer(
            self.physics,
            self.image_size,
            self.camera_id,
            self.randomizer.foreground_geoms,
            self.randomizer.foreground_sites,
            depth_mask=depth_mask,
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
        renders_through_dm_control(self)  # closed at exit while the EGL display is alive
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
        """Object id per pixel of the current state (-1 where nothing is drawn): int32 [S, S]."""
        return self.renderer.segmentation()

    def segmentation_mask(self) -> np.ndarray:
        """The current foreground by a segmentation pass (to check the depth mode against)."""
        return self.renderer.segmentation_mask()

    def scene_geometry(self) -> SceneGeometry:
        """Per-pixel geom, body and depth of the current state (for exact motion)."""
        geoms, bodies, depth = self.renderer.geometry()
        return SceneGeometry(geoms, bodies, depth, self.camera_view())

    def body_poses(self) -> BodyPoses:
        """The bodies' world poses in the current state."""
        return BodyPoses.of(self.physics.data.ptr)

    def camera_view(self) -> CameraView:
        """The rendering camera in the current state (the tracking cameras move)."""
        data, model = self.physics.data.ptr, self.physics.model.ptr
        return CameraView(
            np.array(data.cam_xpos[self.camera_id], np.float64),
            np.array(data.cam_xmat[self.camera_id], np.float64).reshape(3, 3),
            float(model.cam_fovy[self.camera_id]),
            self.image_size,
        )

    def close(self) -> None:
        """Release the dm_control environment and its render contexts."""
        self._running = False
        if not self._closed:
            self._closed = True
            self.physics.free()
