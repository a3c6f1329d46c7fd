"""The transfer benchmark's fixed target data: seeded episodes of every DRP env, with the state.

For each registered DRP environment, :func:`build` rolls out a seeded set of episodes and keeps,
at every step, what the agent sees (pixels and atomic-action tokens, in the replay's layout: row
t holds o_t, the action a_{t-1} that led to it, the reward received on arriving, ``is_first``
at the reset) and what the simulator knows (the probe targets):

- DMC Remastered: joint positions without the root's x (the torso's angle as sin / cos) and
  every joint velocity, read from the physics;
- Meta-World: the hand, gripper and object positions of the task's state vector, and their
  velocities (finite differences over one env step).

Behaviour: DMCR episodes are driven by temporally correlated random actions (Ornstein-Uhlenbeck,
its rate and scale drawn per episode); Meta-World episodes alternate between the task's scripted
policy with OU noise (even episodes) and OU random actions (odd ones). The same spec gives the
same arrays: each episode's env seed and action noise are fixed functions of the spec's seed.
Datasets are cached under ``data/transfer/`` (outside git) and split into fitting episodes (the
first ``fit_episodes``) and held-out ones (the rest), both halves balanced across behaviours.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

import drp_envs  # noqa: E402,F401  (registers the DRP/* ids)
from drp_envs.atomic import ATOMIC_KEYS  # noqa: E402
from drp_envs.registration import DMCR_TASKS, ENV_IDS, METAWORLD_TASKS  # noqa: E402
from drp_envs.sim_corpus import OrnsteinUhlenbeck  # noqa: E402

DEFAULT_DIR = Path(__file__).resolve().parents[1] / "data" / "transfer"
FORMAT = 1
# Meta-World's 39-value state: hand xyz (0:3), gripper opening (3), object 1 xyz (4:7),
# object 2 xyz (11:14); the rest are quaternions, the previous frame and the goal.
MW_POSITIONS = (0, 1, 2, 3, 4, 5, 6, 11, 12, 13)
OU_THETA = (0.05, 0.3)  # per-episode rate of the random actions' OU process
OU_SIGMA = (0.2, 0.5)  # per-episode scale
SCRIPTED_NOISE = 0.1  # OU scale added to Meta-World's scripted actions


@dataclass(frozen=True)
class DataSpec:
    """Which episodes make one env's dataset.

    Attributes:
        env_id: a registered DRP id.
        episodes: episodes in all.
        fit_episodes: the first this many are fitted on; the rest are held out.
        steps: agent steps per episode (each episode has ``steps + 1`` rows, the reset first).
        seed: fixes every episode (env seeds and action noise).
    """

    env_id: str
    episodes: int = 30
    fit_episodes: int = 24
    steps: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if self.env_id not in ENV_IDS:
            raise ValueError(f"env_id must be a registered DRP env {ENV_IDS}, got "
                             f"{self.env_id!r}")
        for name, low in (("episodes", 2), ("fit_episodes", 1), ("steps", 2)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"DataSpec.{name} must be an int >= {low}, got {value!r}")
        if self.fit_episodes >= self.episodes:
            raise ValueError(f"fit_episodes ({self.fit_episodes}) must leave held-out episodes "
                             f"of the {self.episodes}")

    @property
    def file_name(self) -> str:
        slug = self.env_id.removeprefix("DRP/").removesuffix("-v0").lower()
        return (f"{slug}-seed{self.seed}-e{self.episodes}-s{self.steps}.npz")


def episode_seed(spec: DataSpec, index: int) -> int:
    """The seed of episode ``index``: a fixed function of the spec's env, seed and the index."""
    digest = hashlib.sha256(f"transfer:{spec.env_id}:{spec.seed}:{index}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def _dmc_state(physics) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(positions, velocities, position names) of a planar DMC body: every joint but the root's
    x; the root's pitch (``rooty``) as its sine and cosine."""
    model = physics.model
    qpos, qvel = physics.data.qpos, physics.data.qvel
    pos, names = [], []
    for j in range(model.njnt):
        name = model.id2name(j, "joint")
        value = float(qpos[model.jnt_qposadr[j]])
        if name == "rootx":
            continue
        if name == "rooty":
            pos += [np.sin(value), np.cos(value)]
            names += ["sin rooty", "cos rooty"]
        else:
            pos.append(value)
            names.append(name)
    return np.asarray(pos), np.asarray(qvel, dtype=np.float64).copy(), names


def state_names(env_id: str) -> dict[str, list[str]]:
    """The names of the position and velocity targets of ``env_id``."""
    if env_id in METAWORLD_TASKS:
        labels = ["hand x", "hand y", "hand z", "gripper", "obj x", "obj y", "obj z",
                  "obj2 x", "obj2 y", "obj2 z"]
        return {"positions": labels, "velocities": [f"d {n}" for n in labels]}
    env = gym.make(env_id)
    try:
        physics = env.unwrapped.backend.physics
        _, vel, names = _dmc_state(physics)
        vel_names = [physics.model.id2name(j, "joint") for j in range(physics.model.njnt)]
    finally:
        env.close()
    return {"positions": names, "velocities": [f"d {n}" for n in vel_names[:len(vel)]]}


def _policy(env, spec: DataSpec, index: int, rng: np.random.Generator):
    """(label, act(info) -> action) of episode ``index``."""
    space = env.action_space
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    middle, half = (high + low) / 2, (high - low) / 2
    task = METAWORLD_TASKS.get(spec.env_id)
    if task is not None and index % 2 == 0:
        from metaworld.policies import ENV_POLICY_MAP

        scripted = ENV_POLICY_MAP[task]()
        noise = OrnsteinUhlenbeck(low.size, 0.15, SCRIPTED_NOISE, rng)

        def act_scripted(info: dict) -> np.ndarray:
            with warnings.catch_warnings():  # "Constant(s) may be too high": clipped below
                warnings.simplefilter("ignore", UserWarning)
                return scripted.get_action(info["state"]) + noise()

        return "scripted", act_scripted
    ou = OrnsteinUhlenbeck(low.size, rng.uniform(*OU_THETA), rng.uniform(*OU_SIGMA), rng)
    return "random", lambda info: middle + half * ou()


def rollout(spec: DataSpec, index: int, env=None) -> dict[str, np.ndarray | str]:
    """Episode ``index`` of ``spec``: arrays with ``spec.steps + 1`` rows (module docstring)."""
    own = env is None
    if own:
        env = gym.make(spec.env_id, max_episode_steps=spec.steps)
    try:
        seed = episode_seed(spec, index)
        rng = np.random.default_rng(seed)
        label, act = _policy(env, spec, index, rng)
        obs, info = env.reset(seed=seed)
        mw = spec.env_id in METAWORLD_TASKS
        rows: dict[str, list] = {k: [] for k in ("pixels", *ATOMIC_KEYS, "action", "reward",
                                                  "positions", "velocities")}
        low, high = env.action_space.low, env.action_space.high
        action = np.zeros(env.action_space.shape, np.float32)
        reward, prev_pos = 0.0, None
        for t in range(spec.steps + 1):
            for k in ("pixels", *ATOMIC_KEYS):
                rows[k].append(obs[k])
            rows["action"].append(action)
            rows["reward"].append(reward)
            if mw:
                pos = np.asarray(info["state"], np.float64)[list(MW_POSITIONS)]
                vel = np.zeros_like(pos) if prev_pos is None else pos - prev_pos
                prev_pos = pos
            else:
                pos, vel, _ = _dmc_state(env.unwrapped.backend.physics)
            rows["positions"].append(pos)
            rows["velocities"].append(vel)
            if t == spec.steps:
                break
            action = np.clip(act(info), low, high).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            if terminated:
                raise RuntimeError(f"{spec.env_id} ended after {t + 1} steps; the benchmark "
                                   "needs episodes of fixed length")
    finally:
        if own:
            env.close()
    out: dict[str, np.ndarray | str] = {k: np.stack(v) for k, v in rows.items()}
    out["atomic_flow"] = out["atomic_flow"].astype(np.float16)  # half the bytes
    out["reward"] = out["reward"].astype(np.float32)
    out["policy"] = label
    return out


def build(spec: DataSpec, progress: bool = False) -> dict[str, np.ndarray]:
    """Every episode of ``spec`` stacked: [E, steps + 1, ...] arrays, ``policy`` [E] labels."""
    from tqdm import tqdm

    env = gym.make(spec.env_id, max_episode_steps=spec.steps)
    try:
        episodes = [rollout(spec, i, env) for i in tqdm(
            range(spec.episodes), desc=spec.env_id, unit="episode", disable=not progress)]
    finally:
        env.close()
    return {k: np.stack([e[k] for e in episodes]) for k in episodes[0]}


def load(spec: DataSpec, folder: str | Path = DEFAULT_DIR, progress: bool = False
         ) -> dict[str, np.ndarray]:
    """The dataset of ``spec`` from its cache in ``folder``, built and cached if absent."""
    from drp_models.runtime.atomic_write import atomic_write, ensure_folder

    path = Path(folder) / spec.file_name
    meta = {"format": FORMAT, **asdict(spec)}
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as f:
                if json.loads(str(f["meta"])) == meta:
                    return {k: f[k] for k in f.files if k != "meta"}
        except (OSError, ValueError, KeyError) as err:
            warnings.warn(f"{path} is unreadable ({err}); rebuilding it", stacklevel=2)
    data = build(spec, progress)
    ensure_folder(folder)
    with atomic_write(path, "wb") as f:
        np.savez_compressed(f, meta=np.asarray(json.dumps(meta)), **data)
    return data


def split(data: dict[str, np.ndarray], spec: DataSpec
          ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(fitting episodes, held-out episodes) of a dataset."""
    fit = {k: v[:spec.fit_episodes] for k, v in data.items()}
    held = {k: v[spec.fit_episodes:] for k, v in data.items()}
    return fit, held


__all__ = ["DataSpec", "DEFAULT_DIR", "DMCR_TASKS", "METAWORLD_TASKS", "build", "episode_seed",
           "load", "rollout", "split", "state_names"]
