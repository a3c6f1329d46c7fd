"""The simulator pre-training corpus: videos of simulated bodies, rendered from the backends.

DRP pre-trains on Something-Something-V2 (supplementary 10.1). For a corpus that needs no
download, this module renders short videos of simulated bodies whose morphologies are NOT the
evaluation targets: the bodies of the registered DRP tasks (:mod:`drp_envs.registration`: walker,
hopper, cheetah and six Meta-World tasks) are excluded.

* dm_control sources render through :class:`drp_envs.dmc.DMCBackend` with every DMC Remastered
  visual factor redrawn per video (``vary="all"``; the manipulator keeps its camera, whose jitter
  can point it away from the arm) and are driven by exploratory, temporally correlated random
  actions: an Ornstein-Uhlenbeck process or uniform actions held for k steps.
* Meta-World sources render through :class:`drp_envs.metaworld.MetaWorldBackend` and are
  driven by Meta-World's scripted policy of the task plus Ornstein-Uhlenbeck noise, which gives
  purposeful reaching, grasping and pushing; every 3rd step is recorded (80 Hz -> 26.7 fps).

Each video starts after a random number of unrecorded steps (so clips show different phases of
the motion). :func:`render_videos` yields the videos of one source; ``drp videos``
(:mod:`drp_models.data.sim_videos`) writes them as a corpus folder.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drp_envs.registration import DMCR_TASKS, METAWORLD_TASKS

# never rendered into the pre-training corpus: the morphologies of the registered DRP tasks
EVALUATION_TARGETS: tuple[str, ...] = tuple(
    dict.fromkeys([domain for domain, _ in DMCR_TASKS.values()] + list(METAWORLD_TASKS.values()))
)
OU_THETA = (0.05, 0.3)  # mean-reversion rate of the Ornstein-Uhlenbeck actions, drawn per video
OU_SIGMA = (0.15, 0.5)  # OU noise scale (action units per step), drawn per video
HOLD_STEPS = (2, 10)  # steps a held random action lasts, drawn per video
SCRIPTED_NOISE = (0.05, 0.5)  # OU sigma added to Meta-World's scripted actions, drawn per video
MIN_FOREGROUND_PIXELS = 4  # a first frame showing less of the agent is redrawn with a new seed
REDRAWS = 8  # episode seeds tried per video before giving up on visibility


@dataclass(frozen=True)
class Source:
    """One simulated task that videos are rendered from.

    Attributes:
        name: label and file-name prefix, e.g. ``"dmc-finger-spin"``.
        simulator: ``"dmc"`` or ``"metaworld"``.
        task: the dm_control task (``"spin"``) or the Meta-World task (``"push-v3"``).
        domain: the dm_control domain (``"finger"``); ``None`` for Meta-World.
        vary: DMC visual factors redrawn per video (see ``drp_envs.dmc.parse_vary``).
        frame_stride: agent steps per recorded frame (Meta-World runs at 80 Hz with no action
            repeat; recording every 3rd step gives motions large enough for the flow-based
            foreground of the extractor).
    """

    name: str
    simulator: str
    task: str
    domain: str | None = None
    vary: str | tuple[str, ...] = "all"
    frame_stride: int = 1


def _dmc(domain: str, task: str, vary: str | tuple[str, ...] = "all") -> Source:
    return Source(f"dmc-{domain}-{task}".replace("_", "-"), "dmc", task, domain, vary)


def _mw(task: str) -> Source:
    return Source(f"mw-{task.removesuffix('-v3')}", "metaworld", task, frame_stride=3)


_NO_CAMERA = ("background", "floor", "body", "target", "reflectance", "light")
DEFAULT_SOURCES: tuple[Source, ...] = (
    _dmc("humanoid", "walk"),
    _dmc("finger", "spin"),
    _dmc("reacher", "easy"),
    _dmc("cartpole", "swingup"),
    _dmc("acrobot", "swingup"),
    _dmc("pendulum", "swingup"),
    _dmc("fish", "swim"),
    _dmc("swimmer", "swimmer6"),
    _dmc("ball_in_cup", "catch"),
    _dmc("manipulator", "bring_ball", vary=_NO_CAMERA),
    # Meta-World tasks whose reset has no rejection-sampling loop. pick-place, push, basketball
    # and coffee-push redraw their random vector until object and goal are 0.15 m apart; with
    # the fixed per-episode vector that MetaWorldBackend installs, a vector failing that test
    # makes reset() loop forever, so they are left out until the backend resamples it.
    _mw("window-open-v3"),
    _mw("faucet-open-v3"),
    _mw("handle-press-v3"),
    _mw("plate-slide-v3"),
    _mw("sweep-v3"),
    _mw("hammer-v3"),
    _mw("bin-picking-v3"),
    _mw("peg-unplug-side-v3"),
)


def source_by_name(name: str) -> Source:
    """The default source called ``name``."""
    for source in DEFAULT_SOURCES:
        if source.name == name:
            return source
    raise ValueError(
        f"unknown source {name!r}; expected one of {[s.name for s in DEFAULT_SOURCES]}"
    )


def check_sources(sources: Sequence[Source]) -> None:
    """ValueError unless ``sources`` are distinct, well formed and none is an evaluation target."""
    if not sources:
        raise ValueError("sources must hold at least one Source")
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"source names must be unique, got {names}")
    for source in sources:
        if source.simulator not in ("dmc", "metaworld"):
            raise ValueError(f"{source.name}: simulator must be 'dmc' or 'metaworld'")
        if not isinstance(source.frame_stride, int) or source.frame_stride < 1:
            raise ValueError(f"{source.name}: frame_stride must be an int >= 1")
        if source.domain in EVALUATION_TARGETS or source.task in EVALUATION_TARGETS:
            raise ValueError(
                f"{source.name} renders an evaluation target ({source.domain or source.task}); "
                "the pre-training corpus must not contain the downstream morphologies"
            )


class OrnsteinUhlenbeck:
    """Temporally correlated noise: ``x <- x + theta (0 - x) + sigma N(0, 1)``, per dimension."""

    def __init__(self, size: int, theta: float, sigma: float, rng: np.random.Generator) -> None:
        self.theta, self.sigma, self.rng = theta, sigma, rng
        self.x = np.zeros(size)

    def __call__(self) -> np.ndarray:
        self.x = self.x - self.theta * self.x + self.sigma * self.rng.standard_normal(self.x.size)
        return self.x


class HeldRandom:
    """A uniform random action in ``[low, high]``, held for ``hold`` steps at a time."""

    def __init__(self, low: np.ndarray, high: np.ndarray, hold: int, rng: np.random.Generator):
        self.low, self.high, self.hold, self.rng = low, high, hold, rng
        self.steps, self.action = 0, low

    def __call__(self) -> np.ndarray:
        if self.steps % self.hold == 0:
            self.action = self.rng.uniform(self.low, self.high)
        self.steps += 1
        return self.action


class _Recorder:
    """Renders the videos of one source: builds its backend once, then one episode per video."""

    def __init__(self, source: Source, image_size: int) -> None:
        self.source = source
        if source.simulator == "dmc":
            from drp_envs.dmc import DMCBackend

            self.backend: Any = DMCBackend(
                source.domain, source.task, image_size=image_size, action_repeat=2, vary=source.vary
            )
            self.scripted = None
        else:
            from metaworld.policies import ENV_POLICY_MAP

            from drp_envs.metaworld import MetaWorldBackend

            self.backend = MetaWorldBackend(source.task, image_size=image_size)
            self.scripted = ENV_POLICY_MAP[source.task]()
        space = self.backend.action_space
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)

    def _reset(self, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        for _ in range(REDRAWS):
            frame, foreground, info = self.backend.reset(int(rng.integers(2**31 - 1)))
            if int(np.count_nonzero(foreground)) >= MIN_FOREGROUND_PIXELS:
                break
        return frame, info

    def _policy(self, rng: np.random.Generator):
        size = self.low.size
        if self.scripted is not None:
            noise = OrnsteinUhlenbeck(size, 0.15, rng.uniform(*SCRIPTED_NOISE), rng)

            def act(info: dict) -> np.ndarray:
                with warnings.catch_warnings():  # "Constant(s) may be too high": clipped below
                    warnings.simplefilter("ignore", UserWarning)
                    action = self.scripted.get_action(info["state"])
                return action + noise()

            return act
        if rng.random() < 0.5:
            ou = OrnsteinUhlenbeck(size, rng.uniform(*OU_THETA), rng.uniform(*OU_SIGMA), rng)
            middle, half = (self.high + self.low) / 2, (self.high - self.low) / 2
            return lambda info: middle + half * ou()
        held = HeldRandom(
            self.low, self.high, int(rng.integers(HOLD_STEPS[0], HOLD_STEPS[1] + 1)), rng
        )
        return lambda info: held()

    def episode(self, frames: int, seed: int) -> np.ndarray:
        """uint8 [<= frames, S, S, 3]: one video (shorter only if the task terminates)."""
        rng = np.random.default_rng(seed)
        frame, info = self._reset(rng)
        act = self._policy(rng)
        stride = self.source.frame_stride
        skip = stride * int(rng.integers(0, frames // 2 + 1))  # unrecorded steps at the start
        recorded: list[np.ndarray] = [] if skip else [frame]
        step = 0
        while len(recorded) < frames:
            action = np.clip(act(info), self.low, self.high).astype(np.float32)
            frame, _, _, terminated, truncated, info = self.backend.step(action)
            step += 1
            if step >= skip and (step - skip) % stride == 0:
                recorded.append(frame)
            if terminated or truncated:
                break
        return np.stack(recorded or [frame])

    def close(self) -> None:
        self.backend.close()


def video_seed(seed: int, source: str, index: int) -> int:
    """The seed of video ``index`` of ``source``: a fixed function of the three."""
    digest = hashlib.sha256(f"{seed}:{source}:{index}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def render_videos(source: Source, count: int, frames: int, seed: int, image_size: int
                  ) -> Iterator[tuple[str, np.ndarray, float]]:
    """``count`` videos of ``source``, one at a time: (video id, uint8 [<= frames, S, S, 3],
    frames per second). The backend is built once for all of them."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    recorder = _Recorder(source, image_size)
    fps = float(recorder.backend.render_fps) / source.frame_stride
    try:
        for n in range(count):
            video = recorder.episode(frames, video_seed(seed, source.name, n))
            yield f"{source.name}-{n}", video, fps
    finally:
        recorder.close()
