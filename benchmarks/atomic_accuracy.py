"""Atomic actions measured against the simulator's ground truth, for every DRP environment.

The reference comes from the simulator's own state (:mod:`drp_envs.ground_truth`: segmentation
and depth unprojected into each body's frame, moved with the body, projected back), never from
the extractor. Each environment runs ``--steps`` steps per variant from the same seed: uniform
random actions on DMC, Meta-World's scripted policy of the task plus Gaussian noise (sigma
``--noise``) on Meta-World, so that the arm does something. Per variant it reports, over all
valid slots of all steps:

    centre      median end-point error (px) of the flow at the patch centre (the point's
                rounded pixel), and of zero flow at the same places ("zero"); ratio = est/zero
    robot       the same over the patch's pixels that show the robot in o_{t-1}
    track       median distance (px) between a slot's position and the true position of the
                surface point it started on, over the steps where the tracker kept the slot
    persist     mean number of consecutive steps a slot shows one surface point (a slot ends
                when the tracker drops or resamples it, or it is > 2 px off its point)
    cont        share of valid slots that continue their point at the next step
    valid       share of the K slots that are valid
    cover       share of the robot's pixels in o_{t-1} inside at least one valid patch
    ms          time inside the extractor per step

Variants are extractor settings (AtomicConfig fields) on the env's defaults (``default``:
flow on the foreground, points moved by the flow, snapped back onto the foreground, relative
motion filter; ``lk``: the earlier default, Lucas-Kanade checked against the flow);
``simulator`` is the environment's ``atomic_source="simulator"`` mode (exact flow, points moved
by it): an upper bound, not an estimate. Run::

    MUJOCO_GL=egl python benchmarks/atomic_accuracy.py
    MUJOCO_GL=egl python benchmarks/atomic_accuracy.py --envs DRP/WalkerRun-v0 --steps 150 \
        --variants default flow-track
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import drp_envs  # noqa: E402
from drp_envs.atomic import AtomicActionExtractor  # noqa: E402
from drp_envs.ground_truth import SurfacePoints, exact_flow  # noqa: E402
from drp_envs.registration import METAWORLD_TASKS  # noqa: E402

CONTINUE_PX = 2.0  # a slot continues its point while within this distance of it

# name -> AtomicConfig overrides on the env's config ("atomic_source" selects the env mode).
VARIANTS: dict[str, dict] = {
    "default": {},
    "lk": {"tracker": "lk", "snap_distance": 0.0, "flow_on_foreground": False,
           "min_motion_share": 0.0},
    "lk+fg-flow": {"tracker": "lk", "snap_distance": 0.0, "min_motion_share": 0.0},
    "lk+fg+snap+share": {"tracker": "lk"},
    "dis-stock": {"dis_refinement": 5, "dis_patch_stride": 3},
    "flow-track": {"flow_on_foreground": False, "snap_distance": 0.0, "min_motion_share": 0.0},
    "flow-track+snap": {"flow_on_foreground": False, "min_motion_share": 0.0},
    "fg+flow+snap": {"min_motion_share": 0.0},
    "no-motion-filter": {"min_motion_std": 0.0},
    "simulator": {"atomic_source": "simulator"},
}


def _policy(env: gym.Env, seed: int, noise: float) -> Callable[[dict], np.ndarray]:
    """Random actions on DMC; Meta-World's scripted policy plus Gaussian noise."""
    rng = np.random.default_rng(seed)
    space = env.action_space
    backend = env.unwrapped.backend
    if getattr(backend, "task", None) in METAWORLD_TASKS.values():
        from metaworld.policies import ENV_POLICY_MAP

        scripted = ENV_POLICY_MAP[backend.task]()

        def act(info: dict) -> np.ndarray:
            action = scripted.get_action(info["state"]) + rng.normal(0, noise, space.shape)
            return np.clip(action, space.low, space.high).astype(np.float32)

        return act
    return lambda info: rng.uniform(space.low, space.high).astype(np.float32)


def _windows(field: np.ndarray, centres: np.ndarray, p: int) -> np.ndarray:
    """P x P windows of ``field`` [S, S, ...] around integer (x, y) ``centres``, zero outside."""
    b = p // 2
    pad = [(b, p - 1 - b), (b, p - 1 - b)] + [(0, 0)] * (field.ndim - 2)
    padded = np.pad(field, pad)
    return np.stack([padded[y : y + p, x : x + p] for x, y in centres])


class Tally:
    """Accumulates the figures of one (env, variant) run."""

    def __init__(self, k: int) -> None:
        self.centre, self.centre_zero = [], []
        self.robot, self.robot_zero = [], []
        self.track: list[float] = []
        self.runs: list[int] = []
        self.run = np.zeros(k, np.int64)
        self.continued = self.chances = 0
        self.valid: list[float] = []
        self.cover: list[float] = []
        self.seconds = 0.0
        self.steps = 0

    def close_run(self, k: int) -> None:
        if self.run[k]:
            self.runs.append(int(self.run[k]))
        self.run[k] = 0

    def row(self) -> dict[str, float]:
        med = lambda xs: float(np.median(np.concatenate(xs))) if xs else float("nan")  # noqa: E731
        centre, zero = med(self.centre), med(self.centre_zero)
        return {
            "centre": centre,
            "centre_zero": zero,
            "ratio": centre / zero if zero > 0 else float("nan"),
            "robot": med(self.robot),
            "robot_zero": med(self.robot_zero),
            "track": float(np.median(self.track)) if self.track else float("nan"),
            "persist": float(np.mean(self.runs)) if self.runs else float("nan"),
            "cont": self.continued / self.chances if self.chances else float("nan"),
            "valid": float(np.mean(self.valid)),
            "cover": float(np.mean(self.cover)),
            "ms": 1000 * self.seconds / max(self.steps, 1),
        }


def measure(env_id: str, variant: str, steps: int, seed: int, noise: float) -> dict[str, float]:
    """Run ``steps`` steps of ``env_id`` under ``variant``; figures against ground truth."""
    overrides = dict(VARIANTS[variant])
    source = overrides.pop("atomic_source", "estimated")
    env = gym.make(env_id, atomic_source=source)
    base = env.unwrapped
    try:
        if overrides:
            config = dataclasses.replace(base.atomic_config, **overrides)
            base.extractor = AtomicActionExtractor(config)
        ext = base.extractor
        cfg = ext.config
        inner_step = ext.step

        def timed_step(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner_step(*args, **kwargs)
            finally:
                tally.seconds += time.perf_counter() - start

        ext.step = timed_step
        sim = base.backend
        s, p, k = cfg.image_size, cfg.patch_size, cfg.num_points
        tally = Tally(k)
        act = _policy(env, seed, noise)
        _, info = env.reset(seed=seed)
        anchors: list[SurfacePoints | None] = [None] * k
        geometry, poses = sim.scene_geometry(), sim.body_poses()
        for _ in range(steps):
            robot = base.foreground.copy()
            obs, _, terminated, truncated, info = env.step(act(info))
            tally.steps += 1
            next_poses, next_camera = sim.body_poses(), sim.camera_view()
            flow = exact_flow(geometry, poses, next_poses, next_camera)
            valid = obs["atomic_mask"] > 0
            pos = obs["atomic_coords"] * (s - 1)  # in o_{t-1}
            centre = np.clip(np.rint(pos).astype(np.intp), 0, s - 1)
            tally.valid.append(valid.mean())
            covered = np.zeros((s, s), bool)
            new = getattr(ext.tracker, "resampled", np.ones(k, bool))
            lo, hi = p // 2, p - p // 2
            for j in np.flatnonzero(valid):
                x, y = centre[j]
                covered[max(0, y - lo) : y + hi, max(0, x - lo) : x + hi] = True
            tally.cover.append((covered & robot).sum() / max(robot.sum(), 1))
            if valid.any():
                c = centre[valid]
                truth = flow[c[:, 1], c[:, 0]]
                est = obs["atomic_flow"][valid, p // 2, p // 2]
                tally.centre.append(np.linalg.norm(est - truth, axis=-1))
                tally.centre_zero.append(np.linalg.norm(truth, axis=-1))
                gt_win = _windows(flow, c, p)
                on = _windows(robot, c, p)
                diff = np.linalg.norm(obs["atomic_flow"][valid] - gt_win, axis=-1)
                tally.robot.append(diff[on])
                tally.robot_zero.append(np.linalg.norm(gt_win, axis=-1)[on])
            # Tracks: the surface point each slot started on, followed exactly.
            for j in range(k):
                if not valid[j]:
                    tally.close_run(j)
                    anchors[j] = None
                    continue
                if anchors[j] is not None and not new[j]:
                    tally.chances += 1
                    true_xy, _ = anchors[j].positions(poses, geometry.camera)
                    error = float(np.linalg.norm(pos[j] - true_xy[0]))
                    tally.track.append(error)
                    if error <= CONTINUE_PX:
                        tally.continued += 1
                        tally.run[j] += 1
                        continue
                elif anchors[j] is not None:
                    tally.chances += 1  # dropped and resampled: the point was not continued
                tally.close_run(j)
                anchors[j] = SurfacePoints.attach(geometry, poses, pos[j : j + 1])
                tally.run[j] = 1
            geometry, poses = sim.scene_geometry(), next_poses
            if terminated or truncated:
                for j in range(k):
                    tally.close_run(j)
                anchors = [None] * k
                _, info = env.reset()
                geometry, poses = sim.scene_geometry(), sim.body_poses()
        for j in range(k):
            tally.close_run(j)
        return tally.row()
    finally:
        env.close()


COLUMNS = (
    ("centre", "{centre:.2f}/{centre_zero:.2f}", 11),
    ("ratio", "{ratio:.2f}", 6),
    ("robot", "{robot:.2f}/{robot_zero:.2f}", 11),
    ("track", "{track:.2f}", 6),
    ("persist", "{persist:.1f}", 7),
    ("cont", "{cont:.0%}", 5),
    ("valid", "{valid:.0%}", 5),
    ("cover", "{cover:.0%}", 5),
    ("ms", "{ms:.2f}", 5),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(drp_envs.ENV_IDS), help="env ids")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=150, help="steps per env and variant")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.1, help="Meta-World action noise")
    args = parser.parse_args(argv)
    unknown = [e for e in args.envs if e not in drp_envs.ENV_IDS]
    if unknown or args.steps < 2:
        parser.error(f"--envs must be among {drp_envs.ENV_IDS}; --steps >= 2")
    header = f"{'env':30s} {'variant':22s} " + " ".join(f"{n:>{w}s}" for n, _, w in COLUMNS)
    print(header)
    for env_id in args.envs:
        for variant in args.variants:
            row = measure(env_id, variant, args.steps, args.seed, args.noise)
            cells = " ".join(f"{f.format(**row):>{w}s}" for _, f, w in COLUMNS)
            print(f"{env_id:30s} {variant:22s} {cells}", flush=True)
    print(
        f"\n(centre, robot: median end-point error, estimate/zero flow, px; track: median px; "
        f"persist: mean steps; {args.steps} steps from seed {args.seed}; {os.cpu_count()} CPUs)"
    )
    command = shlex.join(
        ["--envs", *args.envs, "--variants", *args.variants, "--steps", str(args.steps),
         "--seed", str(args.seed), "--noise", str(args.noise)]
    )
    print(f"reproduce: MUJOCO_GL={os.environ['MUJOCO_GL']} python benchmarks/atomic_accuracy.py "
          f"{command}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
