"""Does fine-tuning learn? The small preset on DRP/Reach-v0 for several seeds vs a random policy.

Each seed is one ``drp finetune`` run (a subprocess, so seeds can run in parallel with
``--jobs``); its final evaluation (actor mode, ``--eval-episodes`` episodes) is compared with a
uniform random policy evaluated on the same episodes (same env, same episode seeds and
lengths). The score is the success rate on Meta-World (mean return on DMCR); the mean return is
printed too, as it moves long before the success rate does.

Why DRP/Reach-v0: it has a dense reward (Meta-World's shaped reach reward, 0 to 10 a step), a
single goal position per episode and no object to manipulate, the cheapest task on which a
pixel-based Dreamer can show progress. (A DMC task was tried: on DRP/CheetahRun-v0 the
extrinsic reward of early policies is about 0.01-0.02 a step, several times smaller than the
weighted intrinsic bonus, and 400 updates left the return at the random policy's level.)

The default budget: 4000 env steps a seed (1000 random prefill steps instead of Table 5's 5000,
the 100 warm-up updates of IPV, then one update every 5 steps, i.e. ~700 updates), 150-step
episodes instead of 500, evaluations at 2000 and 4000 steps, three seeds as three parallel
one-thread processes (two threads each are many times slower when processes share two cores).
The intrinsic bonus is off by default (``--intrinsic-weight 0``): it is normalised to about 1
a step, so at the paper's weight 1.0 it made up some 40% of the imagined reward after 2500 steps
of an earlier run, where exploration pays off only over the paper's 1e5+ steps. Every other
value is Table 5's. Updates dominate the cost (about 4-5 s each with three processes on two
cores), so a run takes about an hour; on a loaded machine longer.

Without ``--pretrained`` the ``scratch`` variant runs (no pre-trained model needed); with it,
``drp`` (or ``--variant``).

Run::

    python benchmarks/learning.py                       # scratch, 3 seeds, default budget
    python benchmarks/learning.py --pretrained drp-small-sim --variant drp --seeds 3 --jobs 3
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def task_name(env_id: str) -> str:
    return env_id.split("/")[-1].rsplit("-v", 1)[0].lower()


def finetune_command(args: argparse.Namespace, seed: int, logdir: Path) -> list[str]:
    """The ``drp finetune`` command line of one seed."""
    cmd = [sys.executable, "-m", "agents.cli", "finetune", "--env", args.env,
           "--variant", args.variant, "--steps", str(args.steps), "--seed", str(seed),
           "--logdir", str(logdir), "--preset", "small", "--eval-episodes",
           str(args.eval_episodes), "--quiet"]
    if args.pretrained:
        cmd += ["--pretrained", args.pretrained]
    overrides = {
        "prefill": args.prefill,
        "intrinsic_weight": args.intrinsic_weight,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "checkpoint_every": args.steps,
        "log_every": 500,
        "eval_video": False,
    }
    if args.episode_steps:
        overrides.update(episode_steps=args.episode_steps, eval_episode_steps=args.episode_steps)
    for key, value in overrides.items():
        cmd += ["--set", f"{key}={value}"]
    for pair in args.set or []:
        cmd += ["--set", pair]
    return cmd


def run_seed(args: argparse.Namespace, seed: int) -> dict:
    """Fine-tune one seed in a subprocess; returns its evaluation result and wall time."""
    logdir = Path(args.logdir) / f"{args.variant}-{task_name(args.env)}-seed{seed}"
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MUJOCO_GL="egl",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    start = time.time()
    try:
        proc = subprocess.run(finetune_command(args, seed, logdir), cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=args.seed_timeout)
    except subprocess.TimeoutExpired:
        return {"seed": seed, "error": f"timed out after {args.seed_timeout} s"}
    wall = time.time() - start
    if proc.returncode != 0:
        return {"seed": seed, "error": f"exit {proc.returncode}: {proc.stderr[-2000:]}"}
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    result = json.loads(lines[-1])
    return {"seed": seed, "wall_s": wall, "logdir": str(logdir), **result}


def random_baseline(args: argparse.Namespace, seed: int) -> dict:
    """A uniform random policy on the episodes the run's final evaluation uses."""
    import drp_envs  # noqa: F401
    from agents.evaluation import random_policy, run_episodes
    from agents.finetuner import make_env

    env = make_env(args.env, max_episode_steps=args.episode_steps or None)
    try:
        # Finetuner.evaluate() starts its episodes at seed + 1_000_000 by default.
        return run_episodes(env, random_policy(env.action_space, seed), args.eval_episodes,
                            seed=seed + 1_000_000)
    finally:
        env.close()


def _summary(values: list[float]) -> str:
    arr = np.asarray(values, float)
    return f"{arr.mean():.3f} +- {arr.std():.3f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="DRP/Reach-v0")
    parser.add_argument("--variant", default=None,
                        help="default: drp with --pretrained, scratch without")
    parser.add_argument("--pretrained", default=None, help="pre-trained folder or shipped name")
    parser.add_argument("--steps", type=int, default=4000, help="env steps per seed")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    parser.add_argument("--jobs", type=int, default=3, help="seeds run in parallel processes")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--prefill", type=int, default=1000, help="random steps first")
    parser.add_argument("--episode-steps", type=int, default=150,
                        help="episode length (0: the environment's own)")
    parser.add_argument("--intrinsic-weight", type=float, default=0.0,
                        help="lambda of the video-based bonus (the paper: 1.0 Meta-World, 0.1 "
                             "DMCR, for 1e5+ steps; see the module docstring)")
    parser.add_argument("--eval-every", type=int, default=2000, help="env steps between evals")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--logdir", default="runs/learning")
    parser.add_argument("--seed-timeout", type=float, default=None,
                        help="give up on a seed after this many seconds")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="extra FinetuneConfig override (repeatable)")
    args = parser.parse_args(argv)
    if args.variant is None:
        args.variant = "drp" if args.pretrained else "scratch"
    if args.seeds < 1 or args.jobs < 1:
        parser.error("--seeds and --jobs must be >= 1")
    command = "python " + shlex.join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    print(f"{args.env}, variant {args.variant}, {args.steps} steps x {args.seeds} seeds, "
          f"{args.jobs} parallel job(s) x {args.threads} thread(s)")
    print("one seed: " + shlex.join(finetune_command(args, 0, Path(args.logdir) / "...")))
    start = time.time()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        runs = list(pool.map(lambda s: run_seed(args, s), range(args.seeds)))
    total = time.time() - start
    for run in runs:
        if "error" in run:
            print(f"seed {run['seed']} failed: {run['error']}")
    runs = [run for run in runs if "error" not in run]
    if not runs:
        print("every seed failed")
        return 1
    randoms = [random_baseline(args, run["seed"]) for run in runs]
    print(f"{'seed':>4s} {'score':>8s} {'return':>9s} {'random score':>13s} "
          f"{'random return':>14s} {'wall s':>8s}")
    for run, rnd in zip(runs, randoms, strict=True):
        print(f"{run['seed']:4d} {run['score']:8.3f} {np.mean(run['returns']):9.2f} "
              f"{rnd['score']:13.3f} {np.mean(rnd['returns']):14.2f} {run['wall_s']:8.0f}")
    print(f"trained score  {_summary([r['score'] for r in runs])}   "
          f"return {_summary([np.mean(r['returns']) for r in runs])}")
    print(f"random score   {_summary([r['score'] for r in randoms])}   "
          f"return {_summary([np.mean(r['returns']) for r in randoms])}")
    print(f"total wall time {total:.0f} s for {args.seeds} seeds ({args.jobs} job(s) x "
          f"{args.threads} thread(s))")
    print(f"curves: drp plot {args.logdir} --out {args.logdir}/curves.png")
    print(f"command: {command}")
    return 0 if len(runs) == args.seeds else 1


if __name__ == "__main__":
    sys.exit(main())
