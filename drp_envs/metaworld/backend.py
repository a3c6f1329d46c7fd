"""A Meta-World v3 task as a :class:`~drp_envs.base.SimBackend`: fast pixels and foreground.

The backend owns three things Meta-World leaves to its caller:

* Task sampling. ``reset(seed)`` of a Meta-World env does not reproduce the goal (the goal vector is
  drawn before any reseed). Here every reset reseeds the env's generator with the episode seed and
  draws the task's random vector (object and goal positions) from it, as Meta-World's seeded mode
  does: the same seed gives the same episode, different seeds differ. Many tasks (box-close,
  coffee-push, pick-place, ...) reject a vector whose object and goal lie too close and ask for
  another; each request is a fresh draw, and a reset that draws :data:`MAX_VECTOR_DRAWS` vectors
  without one accepted raises instead of looping. (A vector that stays fixed through the reset,
  as ``set_task`` installs, makes such a task loop forever when it fails the check: the
  midpoint of the random space fails it for box-close, coffee-pull, coffee-push and
  disassemble.)
* Rendering. One fixed camera ("corner" by default, as in IPV), drawn at ``image_size`` with the
  shadow map, multisampling and reflections off (many times faster than Meta-World's default
  renderer on CPU: docs/costs.md). The corner cameras look at the table upside down; frames are
  returned upright.
* The foreground mask: pixels of the robot and of every moving object (the bodies with a joint,
  or under one), not of the table, floor, walls or other fixed furniture. It costs no second render
  per step: RGB and depth come from one pass, and the depth is compared against a background depth
  map rendered once per reset with the moving geoms hidden.
"""

from __future__ import annotations

import pickle
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ML1_ARGS_KWARGS
from metaworld.types import Task

from drp_envs.ground_truth import BodyPoses, CameraView, SceneGeometry
from drp_envs.image_size import check_image_size
from drp_envs.processes import claim_gl
from drp_envs.rendering import close_at_exit

EPISODE_STEPS = 500  # Meta-World's max_path_length; supplementary 10.2.2
_FOREGROUND_GROUP = 5  # geom group (unused by Meta-World's assets) holding the moving visual geoms
_HIDDEN_GROUP = 3  # a geom group no scene option shows (unused by Meta-World's assets)
_DEPTH_MARGIN = 0.002  # metres a pixel must lie in front of the background to count as foreground
# Random vectors one reset may draw. The tasks' checks accept a draw with probability 0.3 or more
# (box-close, the strictest, accepts ~36%), so a reset needs at most a few dozen draws; a reset
# that reaches this bound has a check its random space cannot satisfy.
MAX_VECTOR_DRAWS = 1000


def metaworld_task_names() -> list[str]:
    """Every Meta-World v3 task name, sorted (e.g. ``"reach-v3"``, ``"pick-place-v3"``)."""
    return sorted(ALL_V3_ENVIRONMENTS)


def _moving_bodies(model: mujoco.MjModel) -> np.ndarray:
    """Bool [nbody]: bodies with a joint of their own or below one (robot links, objects)."""
    moving = np.zeros(model.nbody, dtype=bool)
    for body in range(1, model.nbody):  # parents precede children in MuJoCo's body order
        parent = model.body_parentid[body]
        moving[body] = model.body_jntnum[body] > 0 or (parent > 0 and moving[parent])
    return moving


class _CameraRenderer:
    """RGB + linear depth of one fixed camera in a single pass, without shadows, AA or reflection.

    Moving visual geoms are moved to their own geom group so that a second scene option can hide
    them: that option renders the background depth used for the foreground mask.
    """

    def __init__(self, model: mujoco.MjModel, image_size: int, camera: str) -> None:
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"camera must be one of {names}, got {camera!r}")
        limit = min(model.vis.global_.offwidth, model.vis.global_.offheight)
        if image_size > limit:
            raise ValueError(f"image_size must be at most {limit} for Meta-World, got {image_size}")
        # The expensive defaults: a 4096 shadow map and 4x multisampling (must precede the context).
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0

        shown = mujoco.MjvOption()
        moving = _moving_bodies(model)[model.geom_bodyid]
        visible = np.array([shown.geomgroup[g] for g in model.geom_group], dtype=bool)
        # Fully transparent geoms draw nothing but still write depth and segmentation ids,
        # punching holes in the mask: hide them outright.
        model.geom_group[visible & (model.geom_rgba[:, 3] == 0)] = _HIDDEN_GROUP
        visible &= model.geom_rgba[:, 3] > 0
        self.foreground_geoms = np.flatnonzero(moving & visible)
        model.geom_group[self.foreground_geoms] = _FOREGROUND_GROUP
        shown.geomgroup[_FOREGROUND_GROUP] = 1
        self._option = shown
        self._background_option = mujoco.MjvOption()  # the same option, foreground group hidden

        self.model = model
        self.size = image_size
        # GL and render contexts are made at the first draw, in the process that draws (see
        # _ensure_context).
        self._gl: Any = None
        self._context: mujoco.MjrContext | None = None
        self._closed = False
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        self.camera_id = cam_id
        self._rect = mujoco.MjrRect(0, 0, image_size, image_size)
        self._rgb = np.empty((image_size, image_size, 3), dtype=np.uint8)
        self._depth = np.empty((image_size, image_size), dtype=np.float32)
        self._background = np.full((image_size, image_size), np.inf, dtype=np.float32)
        extent = model.stat.extent
        self._near = model.vis.map.znear * extent
        self._far = model.vis.map.zfar * extent

    def _ensure_context(self) -> None:
        """Make the GL and MuJoCo render contexts on first use. A vector env's parent builds
        an env only to read its spaces; a GL context made there would hang the workers it
        forks, so none is made before something is drawn."""
        if self._gl is not None:
            return
        if self._closed:
            raise RuntimeError("the Meta-World renderer is closed")
        claim_gl()
        self._gl = mujoco.GLContext(self.size, self.size)
        self._gl.make_current()
        # after MuJoCo's EGL module registered its display's teardown at this first context:
        # the context is freed at exit while the display is alive
        close_at_exit(self)
        self._context = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)

    def _draw(self, data: mujoco.MjData, option: mujoco.MjvOption) -> None:
        self._ensure_context()
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._context)

    def _linear_depth(self) -> np.ndarray:
        # OpenGL's window depth z in [0, 1] (far plane at 1) back to metres along the view axis.
        near, far = self._near, self._far
        return (near * far / (far - self._depth.astype(np.float64) * (far - near))).astype(
            np.float32
        )

    def capture_background(self, data: mujoco.MjData) -> None:
        """Render the depth of the fixed scene (moving geoms hidden) for this episode."""
        self._draw(data, self._background_option)
        self._background = self._linear_depth()

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(frame uint8 [H, W, 3], foreground bool [H, W]) of the current state, upright."""
        self._draw(data, self._option)
        foreground = self._linear_depth() < self._background - _DEPTH_MARGIN
        # readPixels returns rows bottom-up; Meta-World's corner cameras are mounted upside down,
        # so the raw row order is already upright for them.
        return self._rgb.copy(), foreground

    def render_segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """Geom id per pixel (-1 for background), from MuJoCo's segmentation render (slower)."""
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            self._draw(data, self._option)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        rgb = self._rgb.astype(np.int64)
        segid = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16) - 1
        geoms = self._scene.geoms
        lookup = np.full(self._scene.ngeom + 1, -1, dtype=np.int64)
        for i in range(self._scene.ngeom):
            if geoms[i].segid >= 0 and geoms[i].objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[geoms[i].segid] = geoms[i].objid
        return np.where(segid >= 0, lookup[np.clip(segid, 0, self._scene.ngeom)], -1)

    def geometry(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geom id, body id (-1: none) and linear depth (metres, inf where no geom) per pixel,
        from a segmentation render: int32, int32, float32 [H, W], upright as the frames."""
        geoms = self.render_segmentation(data).astype(np.int32)
        depth = self._linear_depth()
        bodies = np.where(geoms >= 0, self.model.geom_bodyid[np.maximum(geoms, 0)], -1)
        return geoms, bodies.astype(np.int32), np.where(geoms >= 0, depth, np.float32(np.inf))

    def close(self) -> None:
        self._closed = True
        if self._gl is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._gl = None
            self._context = None


class MetaWorldBackend:
    """One Meta-World v3 task rendered from a fixed camera, with reproducible episodes.

    Args:
        task: any Meta-World v3 task name (see :func:`metaworld_task_names`).
        image_size: side of the square frames.
        camera: a camera of the Meta-World scene ("corner" as in IPV; also "corner2", "topview",
            ...).

    Episodes last 500 agent steps (no action repeat, truncation at 500, success does not end them).
    Actions are 4-dim in [-1, 1]: hand xyz displacement and gripper effort; Meta-World clips
    out-of-range values to [-1, 1]. Rewards are Meta-World's (0 to 10). ``info`` holds
    ``success`` (0.0 / 1.0), Meta-World's other metrics as floats, and ``state``: the raw 39-dim
    state vector (hand, gripper, objects, previous frame, goal), for scripted policies and probes.
    """

    def __init__(self, task: str, image_size: int = 64, camera: str = "corner") -> None:
        if task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(
                f"unknown Meta-World task {task!r}; expected one of {metaworld_task_names()}"
            )
        check_image_size(image_size)
        self.task = task
        self.image_size = int(image_size)
        self.camera = camera
        self._env = ALL_V3_ENVIRONMENTS[task]()  # no renderer of its own: we draw the frames
        self._seed: int | None = None
        self._draws = 0
        self._task_kwargs = {
            k: v for k, v in ML1_ARGS_KWARGS[task]["kwargs"].items() if k != "task_id"
        }
        self._install_task()
        self._renderer = _CameraRenderer(self._env.model, self.image_size, camera)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.render_fps = 1.0 / self._env.dt
        self.max_episode_steps = EPISODE_STEPS
        self.state: np.ndarray | None = None
        self._steps = 0

    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (for probes: body/geom names, cameras)."""
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data of the current state."""
        return self._env.data

    @property
    def goal(self) -> np.ndarray:
        """The goal position of the current episode (xyz, metres)."""
        return np.array(self._env._target_pos, dtype=np.float64)

    @property
    def foreground_geoms(self) -> np.ndarray:
        """Ids of the geoms the foreground mask covers (robot and moving objects)."""
        return self._renderer.foreground_geoms.copy()

    def _install_task(self) -> None:
        # One MT1-style task fixes the task's options and makes the goal part of the state.
        # The vector it installs is never used: the task's reset asks for its random vector
        # (object and goal positions) through `_get_state_rand_vec`, once per placement and
        # again after each rejection, and every call draws afresh (`_draw_rand_vec`).
        space = self._env._random_reset_space
        data = {
            **self._task_kwargs,
            "rand_vec": (space.low + space.high) / 2,
            "env_cls": type(self._env),
            "partially_observable": False,
        }
        self._env.set_task(Task(env_name=self.task, data=pickle.dumps(data)))
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env._get_state_rand_vec = self._draw_rand_vec  # shadows the class's method

    def _draw_rand_vec(self) -> np.ndarray:
        """A new random vector from the episode's generator (Meta-World's seeded draw, so the
        episodes are those of its ``seeded_rand_vec`` mode), bounded per reset."""
        self._draws += 1
        if self._draws > MAX_VECTOR_DRAWS:
            raise RuntimeError(
                f"Meta-World {self.task}: reset(seed={self._seed}) drew {MAX_VECTOR_DRAWS} "
                "random vectors and the task rejected every one (its random reset space cannot "
                "satisfy its placement check)"
            )
        space = self._env._random_reset_space
        vector = self._env.np_random.uniform(space.low, space.high, size=space.low.size)
        self._env._last_rand_vec = vector
        return vector

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Start the episode fixed by ``seed``: (frame, foreground, info).

        Raises:
            RuntimeError: the task rejected :data:`MAX_VECTOR_DRAWS` random vectors in a row.
        """
        self._seed, self._draws, self.state = int(seed), 0, None
        self._env.seed(self._seed)  # the task's random vector is drawn from this generator
        state, _ = self._env.reset()
        self._steps = 0
        self.state = state
        self._renderer.capture_background(self._env.data)
        frame, foreground = self._renderer.render(self._env.data)
        return frame, foreground, {"state": state.copy(), "success": 0.0}

    def step(
        self, action: np.ndarray, render: bool = True
    ) -> tuple[np.ndarray | None, np.ndarray | None, float, bool, bool, dict[str, Any]]:
        """One agent step (one Meta-World step, 5 physics substeps).

        ``render=False`` skips the frame (frame and foreground are ``None``): for callers that
        keep only every n-th frame, as the pre-training corpus does; the physics is the same.
        """
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if self._steps >= EPISODE_STEPS:
            raise RuntimeError(f"the episode ended after {EPISODE_STEPS} steps; call reset()")
        action = np.asarray(action, dtype=np.float32)
        state, reward, terminated, truncated, mw_info = self._env.step(action)
        self._steps += 1
        self.state = state
        frame, foreground = self._renderer.render(self._env.data) if render else (None, None)
        info = {key: float(value) for key, value in mw_info.items()}
        info["state"] = state.copy()
        truncated = bool(truncated) or self._steps >= EPISODE_STEPS
        return frame, foreground, float(reward), bool(terminated), truncated, info

    def segmentation(self) -> np.ndarray:
        """Geom id per pixel of the current frame (-1 background), from a segmentation render.

        A slower, exact reference for the foreground mask: ``np.isin(seg, foreground_geoms)``.
        """
        return self._renderer.render_segmentation(self._env.data)

    def scene_geometry(self) -> SceneGeometry:
        """Per-pixel geom, body and depth of the current state (for exact motion)."""
        geoms, bodies, depth = self._renderer.geometry(self._env.data)
        return SceneGeometry(geoms, bodies, depth, self.camera_view())

    def body_poses(self) -> BodyPoses:
        """The bodies' world poses in the current state."""
        return BodyPoses.of(self._env.data)

    def camera_view(self) -> CameraView:
        """The rendering camera (fixed); frames are stored bottom row first (upright)."""
        cam, data = self._renderer.camera_id, self._env.data
        return CameraView(
            np.array(data.cam_xpos[cam], np.float64),
            np.array(data.cam_xmat[cam], np.float64).reshape(3, 3),
            float(self._env.model.cam_fovy[cam]),
            self.image_size,
            flip_rows=True,
        )

    def close(self) -> None:
        """Free the GL context and the simulator."""
        self._renderer.close()
        self._env.close()
