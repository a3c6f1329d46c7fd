"""Agent steps per second of every DRP environment, beside its simulator's default and bare costs.

For each env id three cases are measured under uniform random actions, in short interleaved
chunks (the case order rotates every round, so drift and noise on a shared machine hit all
three alike):

    full     ``gymnasium.make(id)``: the DRP env (simulator, fast render, foreground mask, action
             check, atomic-action extraction, Gymnasium wrappers)
    default  the same simulator with its library's default rendering and no tokens:
             DMC: dm_control ``env.step`` x action_repeat + ``physics.render(64, 64, camera_id)``;
             Meta-World: ``gym.make("Meta-World/MT1", render_mode="rgb_array", camera_name=
             "corner", width=64, height=64)``, ``step`` + ``render``
    bare     the work no DRP env can avoid: DMC: dm_control ``env.step`` x action_repeat + one
             64 x 64 render with shadows and anti-aliasing off; Meta-World: one ``step`` of the
             raw Meta-World env + one 64 x 64 render with shadows, anti-aliasing and reflection off
             (both from a persistent ``mujoco.Renderer`` scene)

Also printed: the share of the full step spent inside the atomic-action extractor (its calls
are timed) and full/bare. ``--learned`` adds a fourth interleaved case, the full env with the
learned flow (``atomic_source="learned"``), and prints what it adds to a step: the difference
of the two extractors' time a step (the only work that differs), target (PASS/FAIL) at most
10 ms. Targets (PASS/FAIL): DRP/WalkerRun-v0 and DRP/DrawerOpen-v0 full step
at most 1.3x bare; token share under 15% on every env. Resets are not timed.

``--num-envs N`` also times the collection of ``drp finetune --num-envs N`` (N async workers,
spawn, Gymnasium's shared-memory observations) against one env in-process, in alternating
rounds; target (PASS/FAIL) at N = 2: at least 1.6x one env's env steps/s. It needs N free cores
to mean anything.

Run::

    MUJOCO_GL=egl python benchmarks/env_throughput.py
    MUJOCO_GL=egl python benchmarks/env_throughput.py --steps 300 \
        --envs DRP/WalkerRun-v0 DRP/DrawerOpen-v0
    MUJOCO_GL=egl python benchmarks/env_throughput.py --steps 300 --num-envs 2 \
        --envs DRP/WalkerRun-v0 DRP/Reach-v0
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import drp_envs  # noqa: E402
from drp_envs.registration import DMCR_TASKS, METAWORLD_TASKS  # noqa: E402

IMAGE_SIZE = 64
RATIO_TARGETS = {"DRP/WalkerRun-v0": 1.3, "DRP/DrawerOpen-v0": 1.3}  # max full / bare
TOKEN_SHARE_TARGET = 0.15  # max share of the full step spent extracting tokens
VECTOR_TARGET = 1.6  # min env steps/s of N = 2 async workers over one env in-process
LEARNED_ADDED_MS = 10.0  # max ms the learned flow may add to a step


def vector_rates(env_id: str, num_envs: int, steps: int, rounds: int, seed: int) -> dict:
    """Env steps/s of ``num_envs`` async workers (``gymnasium.make_vec``, spawn, shared-memory
    observations: what ``drp finetune --num-envs`` uses) and of one env in-process (the sync
    vector env of ``--num-envs 1``), timed in alternating rounds of ``steps`` env steps each."""
    venvs = {
        "one env": gym.make_vec(env_id, num_envs=1, vectorization_mode="sync"),
        f"{num_envs} workers": gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="async",
                                            vector_kwargs={"context": "spawn"}),
    }
    seconds = dict.fromkeys(venvs, 0.0)
    counts = dict.fromkeys(venvs, 0)
    try:
        for venv in venvs.values():
            venv.reset(seed=seed)
            venv.action_space.seed(seed)
            for _ in range(5):  # workers started, first renders done
                venv.step(venv.action_space.sample())
        for _ in range(rounds):
            for name, venv in venvs.items():
                n = max(1, steps // venv.num_envs)
                actions = [venv.action_space.sample() for _ in range(n)]
                start = time.perf_counter()
                for action in actions:
                    venv.step(action)
                seconds[name] += time.perf_counter() - start
                counts[name] += n * venv.num_envs
    finally:
        for venv in venvs.values():
            venv.close()
    return {name: counts[name] / seconds[name] for name in venvs}


@dataclass
class Case:
    """One thing to time: ``step(action) -> episode over``, ``reset()`` (untimed), ``close()``."""

    name: str
    step: Callable[[np.ndarray], bool]
    reset: Callable[[], None]
    close: Callable[[], None]
    action_space: gym.spaces.Box
    seconds: float = 0.0
    steps: int = 0
    extra: dict[str, float] = field(default_factory=dict)

    def run(self, actions: np.ndarray) -> None:
        for action in actions:
            start = time.perf_counter()
            over = self.step(action)
            self.seconds += time.perf_counter() - start
            self.steps += 1
            if over:
                self.reset()

    @property
    def rate(self) -> float:
        return self.steps / self.seconds if self.seconds else float("nan")


def _full_case(env_id: str, atomic_source: str = "estimated", name: str = "full") -> Case:
    env = gym.make(env_id, atomic_source=atomic_source)
    extractor = env.unwrapped.extractor
    timed = {"seconds": 0.0}

    def timing(fn: Callable) -> Callable:
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timed["seconds"] += time.perf_counter() - start

        return wrapper

    # Instance attributes shadow the methods DRPEnv calls: every extractor call is timed.
    extractor.step = timing(extractor.step)
    seeds = iter(range(10**6))

    def step(action: np.ndarray) -> bool:
        _, _, terminated, truncated, _ = env.step(action)
        return terminated or truncated

    case = Case(name, step, lambda: env.reset(seed=next(seeds)), env.close, env.action_space)
    case.extra = timed
    return case


def _dmc_cases(domain: str, task: str) -> list[Case]:
    from dm_control import suite

    from drp_envs.dmc.backend import DEFAULT_ACTION_REPEAT, DEFAULT_CAMERA

    camera = DEFAULT_CAMERA.get(domain, 0)
    repeat = DEFAULT_ACTION_REPEAT
    cases = []
    for name in ("default", "bare"):
        dm_env = suite.load(domain, task, task_kwargs={"random": 0})
        physics = dm_env.physics
        spec = dm_env.action_spec()
        space = gym.spaces.Box(spec.minimum, spec.maximum, spec.shape, np.float32)
        if name == "default":

            def render(physics=physics) -> None:
                physics.render(IMAGE_SIZE, IMAGE_SIZE, camera_id=camera)

            close = physics.free
        else:
            physics.model.vis.quality.shadowsize = 0
            physics.model.vis.quality.offsamples = 0
            renderer = mujoco.Renderer(physics.model.ptr, IMAGE_SIZE, IMAGE_SIZE)

            def render(physics=physics, renderer=renderer) -> None:
                renderer.update_scene(physics.data.ptr, camera)
                renderer.render()

            def close(physics=physics, renderer=renderer) -> None:
                renderer.close()
                physics.free()

        def step(action: np.ndarray, dm_env=dm_env, render=render) -> bool:
            for _ in range(repeat):
                time_step = dm_env.step(action)
                if time_step.last():
                    break
            render()
            return time_step.last()

        cases.append(Case(name, step, dm_env.reset, close, space))
    return cases


def _metaworld_cases(task: str) -> list[Case]:
    import metaworld  # registers Meta-World/MT1
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    default_env = gym.make(
        "Meta-World/MT1",
        env_name=task,
        seed=0,
        render_mode="rgb_array",
        camera_name="corner",
        width=IMAGE_SIZE,
        height=IMAGE_SIZE,
    )

    def default_step(action: np.ndarray) -> bool:
        _, _, terminated, truncated, _ = default_env.step(action)
        default_env.render()
        return terminated or truncated

    default = Case(
        "default", default_step, default_env.reset, default_env.close, default_env.action_space
    )

    raw = ALL_V3_ENVIRONMENTS[task]()
    raw.set_task(metaworld.MT1(task, seed=0).train_tasks[0])
    raw.model.vis.quality.shadowsize = 0
    raw.model.vis.quality.offsamples = 0
    renderer = mujoco.Renderer(raw.model, IMAGE_SIZE, IMAGE_SIZE)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def bare_step(action: np.ndarray) -> bool:
        _, _, terminated, truncated, _ = raw.step(action)
        renderer.update_scene(raw.data, "corner")
        renderer.render()
        return terminated or truncated

    def bare_close() -> None:
        renderer.close()
        raw.close()

    bare = Case("bare", bare_step, raw.reset, bare_close, raw.action_space)
    return [default, bare]


def measure(
    env_id: str, steps: int, chunk: int, seed: int, learned: bool = False
) -> dict[str, float]:
    """Interleaved rates of the three cases of ``env_id`` (four with ``learned``) and the full
    step's token share."""
    if env_id in DMCR_TASKS:
        baselines = _dmc_cases(*DMCR_TASKS[env_id])
    elif env_id in METAWORLD_TASKS:
        baselines = _metaworld_cases(METAWORLD_TASKS[env_id])
    else:
        raise ValueError(f"unknown env id {env_id!r}; expected one of {drp_envs.ENV_IDS}")
    cases = [_full_case(env_id), *baselines]
    if learned:
        cases.append(_full_case(env_id, "learned", "learned"))
    rng = np.random.default_rng(seed)
    space = cases[0].action_space
    try:
        for case in cases:
            case.reset()
            case.run(rng.uniform(space.low, space.high, (5, *space.shape)).astype(np.float32))
            case.seconds, case.steps = 0.0, 0  # warm-up not counted
        for case in cases:
            if case.extra:
                case.extra["seconds"] = 0.0
        rounds = max(1, steps // chunk)
        for r in tqdm(range(rounds), desc=env_id, leave=False):
            actions = rng.uniform(space.low, space.high, (chunk, *space.shape)).astype(np.float32)
            for i in range(len(cases)):  # rotate the order every round
                cases[(r + i) % len(cases)].run(actions)
    finally:
        for case in cases:
            case.close()
    full, default, bare = cases[:3]
    result = {
        "full": full.rate,
        "default": default.rate,
        "bare": bare.rate,
        "ratio": bare.rate / full.rate,
        "speedup": full.rate / default.rate,
        "token_share": full.extra["seconds"] / full.seconds,
    }
    if learned:
        net = cases[3]
        result["learned"] = net.rate
        result["learned_share"] = net.extra["seconds"] / net.seconds
        result["added_ms"] = 1000 * (
            net.extra["seconds"] / net.steps - full.extra["seconds"] / full.steps
        )
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="timed steps per case per env")
    parser.add_argument("--envs", nargs="+", default=list(drp_envs.ENV_IDS), help="env ids")
    parser.add_argument("--chunk", type=int, default=25, help="steps per interleaved chunk")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=0,
                        help="also time N async workers against one env in-process (0: skip)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (--num-envs)")
    parser.add_argument("--learned", action="store_true",
                        help="also time the env with the learned flow (atomic_source='learned')")
    args = parser.parse_args(argv)
    unknown = [e for e in args.envs if e not in drp_envs.ENV_IDS]
    if unknown or args.steps < 1 or args.chunk < 1:
        parser.error(f"--envs must be among {drp_envs.ENV_IDS}; --steps/--chunk >= 1")
    if args.num_envs < 0 or args.num_envs == 1 or args.rounds < 1:
        parser.error("--num-envs must be 0 (skip) or >= 2; --rounds >= 1")

    results = {
        env_id: measure(env_id, args.steps, args.chunk, args.seed, args.learned)
        for env_id in args.envs
    }

    print(f"\nagent steps/s, {IMAGE_SIZE}x{IMAGE_SIZE}, random actions, {args.steps} timed steps "
          f"per case in chunks of {args.chunk}, cases interleaved; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    header = f"{'env':32s} {'full':>8s} {'default':>8s} {'bare':>8s} {'full/bare':>10s} "
    print(header + f"{'vs default':>11s} {'tokens':>7s}")
    for env_id, r in results.items():
        print(f"{env_id:32s} {r['full']:8.1f} {r['default']:8.1f} {r['bare']:8.1f} "
              f"{r['ratio']:9.2f}x {r['speedup']:10.1f}x {100 * r['token_share']:6.1f}%")
    print("\n(full/bare: full step time over bare step time; vs default: full steps/s over "
          "default steps/s; tokens: share of the full step inside the extractor)")
    failed = False
    for env_id, limit in RATIO_TARGETS.items():
        if env_id in results:
            ok = results[env_id]["ratio"] <= limit
            failed |= not ok
            print(f"{'PASS' if ok else 'FAIL'}  {env_id} full step <= {limit}x bare: "
                  f"{results[env_id]['ratio']:.2f}x")
    for env_id, r in results.items():
        ok = r["token_share"] < TOKEN_SHARE_TARGET
        failed |= not ok
        print(f"{'PASS' if ok else 'FAIL'}  {env_id} token share < "
              f"{100 * TOKEN_SHARE_TARGET:.0f}%: {100 * r['token_share']:.1f}%")
    if args.learned:
        print("\nlearned flow (atomic_source='learned'), same interleaved rounds:")
        for env_id, r in results.items():
            ok = r["added_ms"] <= LEARNED_ADDED_MS
            failed |= not ok
            print(f"{'PASS' if ok else 'FAIL'}  {env_id} adds {r['added_ms']:.2f} ms a step "
                  f"(<= {LEARNED_ADDED_MS:.0f}): {r['learned']:.1f} steps/s against "
                  f"{r['full']:.1f}, token share {100 * r['learned_share']:.1f}%")
    if args.num_envs:
        print(f"\nenv steps/s of {args.num_envs} async workers (spawn, shared-memory "
              f"observations) against one env in-process, {args.rounds} alternating rounds of "
              f"{args.steps} env steps; load average {os.getloadavg()[0]:.1f}")
        for env_id in args.envs:
            rates = vector_rates(env_id, args.num_envs, args.steps, args.rounds, args.seed)
            one, many = rates["one env"], rates[f"{args.num_envs} workers"]
            ratio = many / one
            line = (f"{env_id:32s} one env {one:7.1f}   {args.num_envs} workers {many:7.1f}   "
                    f"{ratio:.2f}x")
            if args.num_envs == 2:
                ok = ratio >= VECTOR_TARGET
                failed |= not ok
                line = f"{'PASS' if ok else 'FAIL'}  {line} (target >= {VECTOR_TARGET}x)"
            print(line)
    command = shlex.join(
        ["--steps", str(args.steps), "--chunk", str(args.chunk), "--seed", str(args.seed),
         *(["--num-envs", str(args.num_envs), "--rounds", str(args.rounds)]
           if args.num_envs else []),
         *(["--learned"] if args.learned else []),
         "--envs", *args.envs]
    )
    print(f"\nreproduce: MUJOCO_GL={os.environ['MUJOCO_GL']} python benchmarks/env_throughput.py "
          f"{command}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
