"""The simulator pre-training corpus: videos of simulated bodies, rendered from the backends.

DRP pre-trains on Something-Something-V2 (supplementary 10.1). For a corpus that needs no
download, this module renders short videos of every simulated body that is NOT an evaluation
target: the bodies of the registered DRP tasks (:mod:`drp_envs.registration`: walker, hopper,
cheetah and six Meta-World tasks) are excluded, everything else is in :data:`DEFAULT_SOURCES`.

* dm_control: every suite domain but the targets and :data:`LEFT_OUT_DOMAINS`, each with all
  its tasks, rendered through :class:`drp_envs.dmc.DMCBackend` with every DMC Remastered visual
  factor redrawn per video (``vary="all"``; the manipulator and the stacker keep their camera,
  whose jitter points it away from the arm, and dog-fetch renders from the tracking camera the
  other dog tasks use).
* Meta-World: every v3 task but the six targets, rendered through
  :class:`drp_envs.metaworld.MetaWorldBackend`; every 3rd step is recorded by default
  (80 Hz -> 26.7 fps; :func:`with_metaworld_stride` changes it).

Behaviour (:data:`POLICIES`, one per video, cycling with the video index so each source has all
of them in equal shares): ``"scripted"`` is Meta-World's scripted policy of the task plus
Ornstein-Uhlenbeck noise (reaching, grasping, pushing, contact); ``"ou"`` is an
Ornstein-Uhlenbeck process over the action box (smooth, wandering motion) and ``"held"`` a
uniform random action held for a few steps (jerky motion, falls). dm_control has no scripted
policies, so its sources use the two random kinds.

Each video starts after a random number of unrecorded steps (so clips show different phases of
the motion) and is a fixed function of (seed, source, index): :class:`Recorder` renders them;
``drp videos`` (:mod:`drp_models.data.sim_videos`) writes them as a corpus folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import warnings
from collections.abc import Callable, Sequence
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
METAWORLD_STRIDE = 3  # agent steps per recorded Meta-World frame, by default
# The behaviours of each simulator's videos; video n of a source uses policies[n % len].
POLICIES: dict[str, tuple[str, ...]] = {
    "metaworld": ("scripted", "ou", "held"),
    "dmc": ("ou", "held"),
}
# dm_control domains that are not evaluation targets but cannot give a usable video, and why.
LEFT_OUT_DOMAINS: dict[str, str] = {
    "quadruped": "dm_control 1.0.28's quadruped calls np.in1d, which NumPy 2.4 removed: every "
    "reset raises AttributeError",
    "lqr": "its action bounds are +-1e10, so random actions make the physics diverge "
    "(PhysicsError), and its bodies are thin rods a few pixels wide at 64 x 64",
}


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
        camera_id: the DMC camera (``None``: the backend's default for the domain).
    """

    name: str
    simulator: str
    task: str
    domain: str | None = None
    vary: str | tuple[str, ...] = "all"
    frame_stride: int = 1
    camera_id: int | None = None

    @property
    def body(self) -> str:
        """What the videos show, for holding bodies out: the dm_control domain (its tasks share
        a body; the stacker's arm is the manipulator's, and both humanoids count as one), or
        the Meta-World task family, the first word of the task (``door-*`` share the door;
        assembly and disassemble the peg). The Sawyer arm is in every Meta-World task, so a
        Meta-World body is its objects."""
        if self.simulator == "dmc":
            domain = _SAME_DMC_BODY.get(str(self.domain), str(self.domain))
            return f"dmc-{domain}".replace("_", "-").lower()
        family = self.task.split("-")[0]
        return f"mw-{_SAME_METAWORLD_BODY.get(family, family)}"

    @property
    def policies(self) -> tuple[str, ...]:
        """The behaviours of this source's videos, in the order video indices cycle through."""
        return POLICIES[self.simulator]


def _dmc(domain: str, task: str, vary: str | tuple[str, ...] = "all",
         camera_id: int | None = None) -> Source:
    name = f"dmc-{domain}-{task}".replace("_", "-").lower()
    return Source(name, "dmc", task, domain, vary, camera_id=camera_id)


def _mw(task: str) -> Source:
    return Source(f"mw-{task.removesuffix('-v3')}", "metaworld", task,
                  frame_stride=METAWORLD_STRIDE)


_SAME_DMC_BODY = {"stacker": "manipulator", "humanoid_CMU": "humanoid"}
_SAME_METAWORLD_BODY = {"disassemble": "assembly"}
_NO_CAMERA = ("background", "floor", "body", "target", "reflectance", "light")
# Every dm_control suite task of the domains kept (dm_control 1.0.28), in suite order.
_DMC_TASKS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("acrobot", ("swingup", "swingup_sparse")),
    ("ball_in_cup", ("catch",)),
    ("cartpole", ("balance", "balance_sparse", "swingup", "swingup_sparse", "two_poles",
                  "three_poles")),
    ("dog", ("stand", "walk", "trot", "run", "fetch")),
    ("finger", ("spin", "turn_easy", "turn_hard")),
    ("fish", ("upright", "swim")),
    ("humanoid", ("stand", "walk", "run", "run_pure_state")),
    ("humanoid_CMU", ("stand", "walk", "run")),
    ("manipulator", ("bring_ball", "bring_peg", "insert_ball", "insert_peg")),
    ("pendulum", ("swingup",)),
    ("point_mass", ("easy", "hard")),
    ("reacher", ("easy", "hard")),
    ("stacker", ("stack_2", "stack_4")),
    ("swimmer", ("swimmer6", "swimmer15")),
)
# Camera jitter turns the arm of these out of view in ~half of the episodes: camera kept.
_DMC_FIXED_CAMERA = ("manipulator", "stacker")
# dog-fetch's camera 0 follows the ball from afar (the dog is a few pixels); camera 2 is the
# tracking "y-axis" camera that the other dog tasks use as camera 0.
_DMC_CAMERA: dict[tuple[str, str], int] = {("dog", "fetch"): 2}
# Every Meta-World v3 task (metaworld 3.1.1) but the six evaluation targets.
_METAWORLD_TASKS: tuple[str, ...] = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-v3", "button-press-wall-v3", "coffee-button-v3", "coffee-pull-v3",
    "coffee-push-v3", "disassemble-v3", "door-close-v3", "door-open-v3", "door-unlock-v3",
    "drawer-close-v3", "faucet-close-v3", "faucet-open-v3", "hammer-v3", "hand-insert-v3",
    "handle-press-side-v3", "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3",
    "peg-insert-side-v3", "peg-unplug-side-v3", "pick-out-of-hole-v3", "pick-place-v3",
    "pick-place-wall-v3", "plate-slide-back-side-v3", "plate-slide-back-v3",
    "plate-slide-side-v3", "plate-slide-v3", "push-back-v3", "push-v3", "push-wall-v3",
    "reach-wall-v3", "shelf-place-v3", "soccer-v3", "stick-pull-v3", "stick-push-v3",
    "sweep-into-v3", "sweep-v3", "window-close-v3", "window-open-v3",
)
DEFAULT_SOURCES: tuple[Source, ...] = tuple(
    _dmc(domain, task, _NO_CAMERA if domain in _DMC_FIXED_CAMERA else "all",
         _DMC_CAMERA.get((domain, task)))
    for domain, tasks in _DMC_TASKS
    for task in tasks
) + tuple(_mw(task) for task in _METAWORLD_TASKS)


def source_by_name(name: str) -> Source:
    """The default source called ``name``."""
    for source in DEFAULT_SOURCES:
        if source.name == name:
            return source
    raise ValueError(
        f"unknown source {name!r}; expected one of {[s.name for s in DEFAULT_SOURCES]}"
    )


def with_metaworld_stride(sources: Sequence[Source], stride: int) -> tuple[Source, ...]:
    """``sources`` with every Meta-World source recording every ``stride``-th step."""
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"the Meta-World stride must be an int >= 1, got {stride!r}")
    return tuple(
        dataclasses.replace(s, frame_stride=stride) if s.simulator == "metaworld" else s
        for s in sources
    )


def check_sources(sources: Sequence[Source], allow_targets: bool = False) -> None:
    """ValueError unless ``sources`` are distinct, well formed and (unless ``allow_targets``,
    for diagnostics only) none is an evaluation target."""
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
        if not allow_targets and (source.domain in EVALUATION_TARGETS
                                  or source.task in EVALUATION_TARGETS):
            raise ValueError(
                f"{source.name} renders an evaluation target ({source.domain or source.task}); "
                "the pre-training corpus must not contain the downstream morphologies"
            )


def policy_of(source: Source, index: int) -> str:
    """The behaviour of video ``index`` of ``source`` (see :data:`POLICIES`)."""
    return source.policies[index % len(source.policies)]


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


def video_seed(seed: int, source: str, index: int) -> int:
    """The seed of video ``index`` of ``source``: a fixed function of the three."""
    digest = hashlib.sha256(f"{seed}:{source}:{index}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


class Recorder:
    """Renders the videos of one source: builds its backend once, then one episode per video.

    Every video is a fixed function of (seed, source, index, frames, image size): it does not
    depend on which videos this recorder rendered before, so videos can be rendered in any
    order, in any process, and a killed run resumed.
    """

    def __init__(self, source: Source, image_size: int) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.source = source
        if source.simulator == "dmc":
            from drp_envs.dmc import DMCBackend

            self.backend: Any = DMCBackend(
                source.domain, source.task, image_size=image_size, action_repeat=2,
                vary=source.vary, camera_id=source.camera_id,
            )
            self.scripted = None
            self.episode_steps = self.backend.episode_steps
        else:
            from metaworld.policies import ENV_POLICY_MAP

            from drp_envs.metaworld import MetaWorldBackend

            self.backend = MetaWorldBackend(source.task, image_size=image_size)
            self.scripted = ENV_POLICY_MAP[source.task]()
            self.episode_steps = self.backend.max_episode_steps
        space = self.backend.action_space
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.fps = float(self.backend.render_fps) / source.frame_stride

    def _reset(self, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        for _ in range(REDRAWS):
            frame, foreground, info = self.backend.reset(int(rng.integers(2**31 - 1)))
            if int(np.count_nonzero(foreground)) >= MIN_FOREGROUND_PIXELS:
                break
        return frame, info

    def _policy(self, rng: np.random.Generator, kind: str | None = None
                ) -> Callable[[dict], np.ndarray]:
        """The actions of one episode. ``kind`` is one of the source's policies; ``None``
        draws as the first corpora did: scripted on Meta-World, OU or held at even odds on
        dm_control."""
        if kind is None:
            kind = "scripted" if self.scripted is not None else (
                "ou" if rng.random() < 0.5 else "held")
        if kind not in self.source.policies:
            raise ValueError(f"{self.source.name} has policies {self.source.policies}, "
                             f"not {kind!r}")
        size = self.low.size
        if kind == "scripted":
            noise = OrnsteinUhlenbeck(size, 0.15, rng.uniform(*SCRIPTED_NOISE), rng)

            def act(info: dict) -> np.ndarray:
                with warnings.catch_warnings():  # "Constant(s) may be too high": clipped below
                    warnings.simplefilter("ignore", UserWarning)
                    action = self.scripted.get_action(info["state"])
                return action + noise()

            return act
        if kind == "ou":
            ou = OrnsteinUhlenbeck(size, rng.uniform(*OU_THETA), rng.uniform(*OU_SIGMA), rng)
            middle, half = (self.high + self.low) / 2, (self.high - self.low) / 2
            return lambda info: middle + half * ou()
        held = HeldRandom(
            self.low, self.high, int(rng.integers(HOLD_STEPS[0], HOLD_STEPS[1] + 1)), rng
        )
        return lambda info: held()

    def _step(self, action: np.ndarray, render: bool) -> tuple:
        if self.source.simulator == "metaworld":  # frames between recorded ones are not drawn
            return self.backend.step(action, render=render)
        return self.backend.step(action)

    def episode(self, frames: int, seed: int, policy: str | None = None) -> np.ndarray:
        """uint8 [<= frames, S, S, 3]: one video (shorter only if the task terminates).

        ``policy``: one of the source's :attr:`~Source.policies` (``None``: see ``_policy``).
        """
        rng = np.random.default_rng(seed)
        first, info = self._reset(rng)
        act = self._policy(rng, policy)
        stride = self.source.frame_stride
        room = (self.episode_steps - stride * (frames - 1)) // stride  # the clip fits the episode
        skip = stride * int(rng.integers(0, max(0, min(frames // 2, room)) + 1))
        recorded: list[np.ndarray] = [] if skip else [first]
        step = 0
        while len(recorded) < frames:
            step += 1
            keep = step >= skip and (step - skip) % stride == 0
            action = np.clip(act(info), self.low, self.high).astype(np.float32)
            frame, _, _, terminated, truncated, info = self._step(action, render=keep)
            if keep:
                recorded.append(frame)
            if terminated or truncated:
                break
        return np.stack(recorded or [first])

    def clip(self, index: int, frames: int, seed: int) -> tuple[str, np.ndarray, str]:
        """Video ``index`` of the source: (video id, uint8 [<= frames, S, S, 3], policy)."""
        policy = policy_of(self.source, index)
        video = self.episode(frames, video_seed(seed, self.source.name, index), policy)
        return f"{self.source.name}-{index}", video, policy

    def close(self) -> None:
        self.backend.close()


_Recorder = Recorder  # the name drp_models.flow.data imports
