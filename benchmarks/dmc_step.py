"""DMC Remastered step throughput against the bare simulator work it cannot avoid.

Measured, in alternating rounds (these machines are shared and drift), steps per second of:

    bare            2 physics steps + dm_control ``physics.render(64, 64, camera_id)``
                    (shadows and anti-aliasing off; allocates a scene per call, as dm_control does)
    bare_scene      2 physics steps + one RGB render from a persistent scene (the tightest bound)
    backend         DMCBackend.step: 2 physics steps + RGB + foreground (the "auto" mode: for
                    walker/hopper/cheetah the depth of the RGB pass against the floor planes)
    backend_seg     DMCBackend.step with foreground="segmentation" (a second, segmentation pass)
    env             DMCRemasteredEnv.step: backend + action check + atomic-action extraction

and the cost of a reset (all seven factors, textures re-uploaded). The performance target is
``env`` costing at most 1.3x ``bare``. Cases run in many short interleaved rounds; the median and
the best round are printed: on a loaded machine the best round is the better estimate of the
intrinsic cost, and the ratios are computed from both.

Run::

    MUJOCO_GL=egl python benchmarks/dmc_step.py
    MUJOCO_GL=egl python benchmarks/dmc_step.py --domain cheetah --task run --steps 200 --rounds 20
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from drp_envs.dmc import DMCBackend, DMCRemasteredEnv  # noqa: E402


def _rate(step: Callable[[], bool], reset: Callable[[], None], steps: int) -> float:
    reset()
    start = time.perf_counter()
    for _ in range(steps):
        if step():
            reset()
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="walker")
    parser.add_argument("--task", default="run")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=100, help="agent steps per round")
    parser.add_argument("--rounds", type=int, default=12)
    args = parser.parse_args(argv)
    size = args.image_size

    backend = DMCBackend(args.domain, args.task, image_size=size)
    backend_seg = DMCBackend(args.domain, args.task, image_size=size, foreground="segmentation")
    env = DMCRemasteredEnv(args.domain, args.task, image_size=size)
    rng = np.random.default_rng(0)
    space = backend.action_space
    actions = rng.uniform(space.low, space.high, (1000, *space.shape)).astype(np.float32)
    counter = {"t": 0}

    def action() -> np.ndarray:
        counter["t"] += 1
        return actions[counter["t"] % len(actions)]

    dm_env, physics, cam = backend.env, backend.physics, backend.camera_id

    def bare() -> bool:
        a = action()
        dm_env.step(a)
        dm_env.step(a)
        physics.render(size, size, camera_id=cam)
        return False

    def bare_scene() -> bool:
        a = action()
        dm_env.step(a)
        dm_env.step(a)
        backend.renderer.render(foreground=False)
        return False

    def backend_step() -> bool:
        _, _, _, terminated, truncated, _ = backend.step(action())
        return terminated or truncated

    def backend_seg_step() -> bool:
        _, _, _, terminated, truncated, _ = backend_seg.step(action())
        return terminated or truncated

    def env_step() -> bool:
        _, _, terminated, truncated, _ = env.step(action())
        return terminated or truncated

    cases: dict[str, tuple[Callable[[], bool], Callable[[], None]]] = {
        "bare": (bare, lambda: backend.reset(0)),
        "bare_scene": (bare_scene, lambda: backend.reset(0)),
        "backend": (backend_step, lambda: backend.reset(0)),
        "backend_seg": (backend_seg_step, lambda: backend_seg.reset(0)),
        "env": (env_step, lambda: env.reset(seed=0)),
    }
    rates: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, (step, reset) in cases.items():
            rates[name].append(_rate(step, reset, args.steps))

    resets = []
    for seed in range(20):
        start = time.perf_counter()
        backend.reset(seed)
        resets.append(time.perf_counter() - start)

    print("command:", shlex.join([sys.executable, *sys.argv]))
    print(
        f"task {args.domain}/{args.task}, {size}x{size}, {args.rounds} rounds x {args.steps}, "
        f"foreground mode {backend.foreground_mode!r}"
    )
    median = {name: float(np.median(r)) for name, r in rates.items()}
    best = {name: float(np.max(r)) for name, r in rates.items()}
    for name in rates:
        cost_median, cost_best = median["bare"] / median[name], best["bare"] / best[name]
        print(
            f"{name:>11}: median {median[name]:6.1f} steps/s (cost {cost_median:.2f}x bare), "
            f"best round {best[name]:6.1f} (cost {cost_best:.2f}x bare)"
        )
    print(
        f"env cost vs bare_scene: median {median['bare_scene'] / median['env']:.2f}x, "
        f"best {best['bare_scene'] / best['env']:.2f}x"
    )
    print(f"reset: {1e3 * float(np.median(resets)):.1f} ms median over 20 seeds")
    backend.close()
    backend_seg.close()
    env.close()


if __name__ == "__main__":
    main()
