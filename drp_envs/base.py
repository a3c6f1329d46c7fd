"""The observation contract shared by every DRP environment.

A :class:`DRPEnv` composes a simulator backend (which renders frames and foreground masks) with
the atomic-action extractor (which turns consecutive frames into flow patches at tracked
keypoints). Observations are ``pixels`` and the atomic-action tokens of the extractor's
:class:`~drp_envs.atomic.TokenSpec` (the table of :mod:`drp_envs.atomic.spec`); the spaces are
built from it.

At reset there is no previous frame: flow and mask are zero.

Where the tokens come from (``atomic_source``, which sets :attr:`AtomicConfig.flow`):
``"estimated"`` (the default, and the only source pre-training videos have) runs the extractor
on the rendered frames with the default estimator; ``"dis"`` and ``"learned"`` name the
estimator (OpenCV's DIS, or the network trained on the simulators' exact flow,
:mod:`drp_envs.atomic.learned_flow`); ``"simulator"`` is an upper-bound ablation: the flow is the
simulator's exact flow (:mod:`drp_envs.ground_truth`) and the points move with it, so the tokens
hold no estimation error. Its cost is one extra segmentation pass a step.

Actions: a wrong shape or a non-finite value raises ``ValueError``; values outside the bounds
are clipped to them (as Meta-World does).

Gymnasium conventions: render contexts are made at the first render, in the process that
renders (``gymnasium.make_vec(..., vectorization_mode="async")`` works with its default
context); inside a worker process the env ends the process when its parent dies; an env can be
pickled or deep-copied (the copy is rebuilt from the constructor arguments and replays the
current episode's actions from its seed, so it continues exactly; the cost grows with the
episode's length); a closed env raises ``RuntimeError``; ``render_mode`` is ``None`` or
``"rgb_array"`` (``"human"`` is refused at ``make``: the envs render offscreen).
"""

from __future__ import annotations

from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from drp_envs.atomic import AtomicActionExtractor, AtomicConfig
from drp_envs.ground_truth import SimulatorMotion
from drp_envs.processes import exit_with_parent
from drp_envs.rendering import close_at_exit

ATOMIC_SOURCES = ("estimated", "dis", "learned", "simulator")


class SimBackend(Protocol):
    """What a simulator must provide to become a DRP environment."""

    action_space: spaces.Box
    render_fps: float

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Start an episode fully determined by ``seed``: (frame, foreground, info)."""

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one agent step: (frame, foreground, reward, terminated, truncated, info)."""

    def close(self) -> None: ...


class DRPEnv(gym.Env):
    """Pixels plus atomic-action tokens over a :class:`SimBackend`.

    Args:
        backend: the simulator, already built at ``image_size``.
        num_points: K, tokens per frame.
        patch_size: P, side of each flow patch.
        image_size: side of the square frames.
        render_mode: ``None`` or ``"rgb_array"`` (returns the current frame).
        atomic_mode: ``"local"`` (K patches at tracked points) or ``"global"`` (one token: the
            whole flow field resized to P x P, the paper's Global Flow ablation).
        atomic_source: ``"estimated"`` (flow estimated from the frames by the default
            estimator), ``"dis"`` or ``"learned"`` (that estimator), or ``"simulator"``
            (exact flow from the simulator's state, points moved with it: an upper-bound
            ablation; the backend must provide scene geometry, see
            :class:`~drp_envs.ground_truth.GroundTruthSource`).
    """

    render_modes = ("rgb_array",)

    # A property, not a class dict: gymnasium.make reads the class's metadata and would wrap a
    # render_mode "human" it does not find listed there in HumanRendering (which needs pygame
    # and a display, and fails only at reset). It skips a property, so the mode reaches the
    # constructor, which refuses it at once with a clear message.
    @property
    def metadata(self) -> dict[str, Any]:  # type: ignore[override]
        return self.__dict__.get("_metadata", {"render_modes": ["rgb_array"], "render_fps": 30})

    @metadata.setter
    def metadata(self, value: dict[str, Any]) -> None:
        self.__dict__["_metadata"] = value

    def __init__(
        self,
        backend: SimBackend,
        num_points: int = 16,
        patch_size: int = 16,
        image_size: int = 64,
        render_mode: str | None = None,
        atomic_mode: str = "local",
        atomic_source: str = "estimated",
    ) -> None:
        check_render_mode(render_mode)
        if atomic_source not in ATOMIC_SOURCES:
            raise ValueError(
                f"atomic_source must be one of {ATOMIC_SOURCES}, got {atomic_source!r}"
            )
        exit_with_parent()
        self.backend = backend
        self.render_mode = render_mode
        self.metadata = {"render_modes": list(self.render_modes), "render_fps": backend.render_fps}
        self.atomic_source = atomic_source
        self.atomic_config = AtomicConfig(
            num_points=num_points,
            patch_size=patch_size,
            image_size=image_size,
            mode=atomic_mode,
            **_flow_fields(atomic_source),
        )
        simulated = self.atomic_config.flow == "simulator"
        self._motion = SimulatorMotion(backend) if simulated else None
        self.extractor = AtomicActionExtractor(self.atomic_config)
        self.action_space = backend.action_space
        self.observation_space = self.atomic_config.spec.observation_space()
        self._frame: np.ndarray | None = None
        self._foreground: np.ndarray | None = None
        self._closed = False
        self._episode_seed: int | None = None
        self._actions: list[np.ndarray] = []  # this episode's clipped actions, for copies
        # Set by subclasses: the keyword arguments that rebuild this env (for pickling).
        self._init_kwargs: dict[str, Any] | None = None
        close_at_exit(self)  # if left open, closed at exit before the EGL display goes

    def _observation(self, tokens: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"pixels": self._frame, **tokens}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self._check_open()
        super().reset(seed=seed)
        # One integer drawn from the env's generator fixes the episode: look, initial state,
        # goal and keypoint sampling. reset(seed=s) therefore reproduces it exactly, and
        # reset() without a seed continues a reproducible sequence.
        episode_seed = int(self.np_random.integers(2**31 - 1))
        frame, foreground, info = self._start(episode_seed)
        tokens = self.extractor.reset(frame, foreground=foreground, seed=episode_seed)
        return self._observation(tokens), {**info, "episode_seed": episode_seed}

    def _start(self, episode_seed: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        frame, foreground, info = self.backend.reset(episode_seed)
        self._episode_seed, self._actions = episode_seed, []
        self._frame, self._foreground = frame, foreground
        if self._motion is not None:
            self._motion.capture()
        return frame, foreground, info

    def check_action(self, action: Any) -> np.ndarray:
        """Validate ``action`` against the action space and clip it to the bounds."""
        space = self.action_space
        try:
            arr = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"action must be numeric, expected {space}") from err
        if arr.shape != space.shape:
            raise ValueError(f"action has shape {arr.shape}, expected {space}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action contains NaN or inf: {arr}; expected {space}")
        return np.clip(arr, space.low, space.high).astype(space.dtype)

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        self._check_open()
        if self._frame is None:
            raise RuntimeError("call reset() before step()")
        clipped = self.check_action(action)
        frame, foreground, reward, terminated, truncated, info = self.backend.step(clipped)
        self._actions.append(clipped)
        self._frame, self._foreground = frame, foreground
        exact = None if self._motion is None else self._motion.flow()
        tokens = self.extractor.step(frame, foreground=foreground, flow=exact)
        return self._observation(tokens), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        self._check_open()
        if self.render_mode == "rgb_array":
            return None if self._frame is None else self._frame.copy()
        return None

    @property
    def foreground(self) -> np.ndarray | None:
        """The current frame's foreground mask (bool [H, W]) from the renderer's segmentation."""
        return self._foreground

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.backend.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"this {type(self).__name__} is closed; make a new one")

    def __getstate__(self) -> dict[str, Any]:
        if self._init_kwargs is None:
            raise TypeError(
                f"{type(self).__name__} cannot be pickled or copied: it was built around a "
                "backend object, not from arguments; build it with DMCRemasteredEnv, "
                "MetaWorldEnv or gymnasium.make"
            )
        rng = None if self._np_random is None else self._np_random.bit_generator.state
        return {
            "init_kwargs": self._init_kwargs,
            "closed": self._closed,
            "episode_seed": self._episode_seed if self._frame is not None else None,
            "actions": list(self._actions),
            "np_random": rng,
            "np_random_seed": self._np_random_seed,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Rebuild from the constructor arguments (the simulator and its renderer do not
        # pickle), then replay the episode: the simulator is deterministic, so the copy ends in
        # exactly the same state, tokens included.
        type(self).__init__(self, **state["init_kwargs"])
        if state["np_random"] is not None:
            generator = np.random.Generator(np.random.PCG64())
            generator.bit_generator.state = state["np_random"]
            self._np_random, self._np_random_seed = generator, state["np_random_seed"]
        if state["episode_seed"] is not None:
            seed = state["episode_seed"]
            frame, foreground, _ = self._start(seed)
            self.extractor.reset(frame, foreground=foreground, seed=seed)
            for action in state["actions"]:
                frame, foreground, *_ = self.backend.step(action)
                self._actions.append(action)
                self._frame, self._foreground = frame, foreground
                exact = None if self._motion is None else self._motion.flow()
                self.extractor.step(frame, foreground=foreground, flow=exact)
        if state["closed"]:
            self.close()


def _flow_fields(atomic_source: str) -> dict[str, str]:
    """The :class:`AtomicConfig` fields an ``atomic_source`` sets."""
    if atomic_source == "estimated":
        return {}
    if atomic_source == "simulator":
        return {"flow": "simulator", "tracker": "flow"}
    return {"flow": atomic_source}


def check_render_mode(render_mode: str | None) -> None:
    """Raise ``ValueError`` unless ``render_mode`` is None or ``"rgb_array"``."""
    if render_mode == "human":
        raise ValueError(
            "render_mode='human' is not supported: DRP environments render offscreen "
            "(headless); use render_mode='rgb_array' and show env.render() yourself"
        )
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
