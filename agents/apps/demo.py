"""``drp demo`` (what ``make demo`` runs): a short fine-tuning run from the shipped weights.

Fine-tunes the small preset on ``DRP/Reach-v0`` from ``drp-small-sim`` for a budget that ends
within about 15 minutes on two CPU cores, then evaluates the agent beside a random policy on the
same episode seeds, and writes a learning-curve PNG and an evaluation video.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.apps.plotting import run_curve
from agents.run.evaluation import random_policy, run_episodes
from agents.run.finetuner import Finetuner
from agents.run.persistence import ResumeMismatchError
from drp_models.runtime.atomic_write import atomic_write, write_text
from drp_models.runtime.figures import pyplot

DEMO_ENV = "DRP/Reach-v0"
DEMO_PRETRAINED = "drp-small-sim"
# Budget of the demo, sized for two CPU cores (the README gives the measured time and result):
# the learning benchmark's budget on DRP/Reach-v0 (benchmarks/learning.py), with 10 warm-up
# updates instead of IPV's 100.
DEMO_STEPS = 4000  # env steps in all, the first 1000 of them random prefill
DEMO_EPISODES = 10  # final evaluation episodes of the agent and of the random policy
DEMO_OVERRIDES: dict[str, Any] = {
    "prefill": 1000,  # Table 5 has 5000 on Meta-World, for 255k-step runs
    "warmup_updates": 10,  # IPV uses 100; the demo has about 600 updates in all
    "episode_steps": 150,  # Meta-World's 500-step episodes cut to 150, as in the benchmark
    "eval_episode_steps": 150,
    "eval_every": 1000,  # env steps between the learning curve's evaluation points (the
    # point at the end of the prefill shows the untrained actor)
    "eval_episodes": 3,  # per learning-curve point
    "log_every": 250,
    "checkpoint_every": 1000,
}


def curve_points(logdir: str | Path, final: tuple[int, float]) -> tuple[np.ndarray, np.ndarray]:
    """The evaluation points of the demo's learning curve: (env steps, mean return).

    Every ``eval/return`` of the run's metrics.jsonl at its env step, then ``final`` (env
    steps, mean return of the final evaluation, which has more episodes); a logged point at the
    final step is replaced by it."""
    x, y = run_curve(logdir, "eval/return")
    if len(x) and x[-1] == final[0]:
        x, y = x[:-1], y[:-1]
    return np.append(x, final[0]), np.append(y, final[1])


def learning_curve_figure(
    logdir: str | Path, random_score: float, final: tuple[int, float], env_id: str = DEMO_ENV
) -> Any:
    """The demo's figure (a matplotlib Figure, 1200 x 456 pixels at its 120 dpi): the evaluation
    return (:func:`curve_points`, the first line of the left axes), the training episodes' returns
    and the random policy's score on the left; the fine-tuning losses on the right."""
    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=120)
    axes[0].plot(*curve_points(logdir, final), "o-", label="DRP agent (actor mode)")
    tx, ty = run_curve(logdir, "train/return")
    if len(tx):
        axes[0].plot(tx, ty, "s", alpha=0.6, label="training episodes")
    axes[0].axhline(random_score, color="gray", ls="--", label="random policy")
    axes[0].set_xlabel("env steps")
    axes[0].set_ylabel("episode return")
    axes[0].set_title(f"{env_id}: evaluation return")
    axes[0].legend(fontsize="small")
    losses = (("wm/loss_action", "L_action (Eq. 9)"), ("wm/loss_reward", "reward NLL"),
              ("dae/loss_mae_ft", "L_MAE ft (Eq. 7)"))
    for key, label in losses:
        lx, ly = run_curve(logdir, key)
        if len(lx):
            axes[1].plot(lx, ly / max(abs(ly[0]), 1e-9), label=label)
    axes[1].set_xlabel("env steps")
    axes[1].set_ylabel("loss / first value")
    axes[1].set_title("fine-tuning losses")
    if axes[1].lines:  # none before the first update
        axes[1].legend(fontsize="small")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_learning_curve(
    logdir: str | Path, random_score: float, final: tuple[int, float], out_png: str | Path,
    env_id: str = DEMO_ENV,
) -> Path:
    """Save :func:`learning_curve_figure` as a PNG, atomically (a full disk or an unwritable
    folder is a one-line ``FileWriteError``); returns ``out_png``."""
    plt = pyplot()
    fig = learning_curve_figure(logdir, random_score, final, env_id)
    try:
        with atomic_write(out_png) as f:
            fig.savefig(f, format="png")
    finally:
        plt.close(fig)
    return Path(out_png)


def _eval_env_kwargs(ft: Finetuner) -> dict[str, Any]:
    steps = ft.config.eval_episode_steps
    return {} if steps is None else {"max_episode_steps": steps}


def _open_run(run: Path, env_id: str, **kwargs: Any) -> Finetuner:
    """The demo's run in ``run``: resumed when the folder holds a demo run of these settings
    (an interrupted ``make demo`` goes on where it stopped). A run made with other settings, e.g.
    by a version of drp with other defaults, is moved aside to ``run.previous`` (``-2``, ...) and
    the demo starts afresh."""
    try:
        return Finetuner.from_env(env_id, logdir=run, **kwargs)
    except ResumeMismatchError as err:
        aside = run.with_name(f"{run.name}.previous")
        n = 1
        while aside.exists():
            n += 1
            aside = run.with_name(f"{run.name}.previous-{n}")
        run.rename(aside)
        print(f"{run} held a run made with other settings ({'; '.join(err.problems)}): moved "
              f"it to {aside}, starting afresh", file=sys.stderr)
        return Finetuner.from_env(env_id, logdir=run, **kwargs)


def run_demo(
    out_dir: str | Path = "runs/demo",
    steps: int = DEMO_STEPS,
    episodes: int = DEMO_EPISODES,
    seed: int = 0,
    pretrained: str = DEMO_PRETRAINED,
    env_id: str = DEMO_ENV,
    preset: str = "small",
    **overrides: Any,
) -> dict[str, Any]:
    """Fine-tune, evaluate against a random policy, and write ``curve.png``, ``eval.mp4`` (the
    first evaluation episode of the agent) and ``result.json``, each atomically.

    ``overrides`` are FinetuneConfig fields on top of :data:`DEMO_OVERRIDES`.
    """
    out = Path(out_dir)
    start = time.time()
    ft = _open_run(out / "run", env_id, pretrained=pretrained, variant="drp", preset=preset,
                   seed=seed, **{**DEMO_OVERRIDES, **overrides})
    try:
        ft.train(steps)
        eval_seed = 10_000 + seed  # episodes never seen in training, the same for both policies
        agent = ft.evaluate(episodes=episodes, video_path=out / "eval.mp4", seed=eval_seed)
        rand = run_episodes(env_id, random_policy(ft.action_space, seed), episodes,
                            seed=eval_seed, env_kwargs=_eval_env_kwargs(ft))
        agent_return, random_return = float(np.mean(agent["returns"])), float(
            np.mean(rand["returns"]))
        final = (ft.env_steps, agent_return)
        curve = write_learning_curve(out / "run", random_return, final, out / "curve.png",
                                     env_id)
        result = {
            "env": env_id,
            "env_steps": ft.env_steps,
            "updates": ft.updates,
            "agent_return": agent_return,
            "agent_returns": agent["returns"],
            "agent_success_rate": agent["success_rate"],
            "agent_lengths": agent["lengths"],
            "random_return": random_return,
            "random_returns": rand["returns"],
            "random_success_rate": rand["success_rate"],
            "minutes": (time.time() - start) / 60,
            "curve": str(curve),
            "video": str(out / "eval.mp4"),
            "run": str(out / "run"),
        }
        write_text(out / "result.json", json.dumps(result, indent=1) + "\n")
    finally:
        ft.close()  # also on a failed write: the run folder's lock is released
    return result


def _check_arguments(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line, or None."""
    if args.steps < 1:
        return f"--steps must be >= 1, got {args.steps}"
    if args.episodes < 1:
        return f"--episodes must be >= 1, got {args.episodes}"
    if Path(args.out).exists() and not Path(args.out).is_dir():
        return f"--out {args.out} is a file; give a folder for the demo's outputs"
    return None


def _run(args: argparse.Namespace) -> int:
    problem = _check_arguments(args)
    if problem is not None:
        from drp_models.runtime.command_errors import report

        return report("demo", problem)
    r = run_demo(args.out, steps=args.steps, episodes=args.episodes, seed=args.seed)
    spread = np.std(r["agent_returns"]), np.std(r["random_returns"])
    print(f"\n{r['env']} after {r['env_steps']} env steps ({r['updates']} updates, "
          f"{r['minutes']:.1f} min):")
    success = {k: r[f"{k}_success_rate"] for k in ("agent", "random")}
    tail = {k: "" if v is None else f", success rate {v:.2f}" for k, v in success.items()}
    print(f"  DRP agent return     {r['agent_return']:8.1f} +- {spread[0]:.1f}{tail['agent']}")
    print(f"  random policy return {r['random_return']:8.1f} +- {spread[1]:.1f}"
          f"{tail['random']}")
    print(f"  (the same {len(r['agent_returns'])} evaluation episodes for both)")
    print(f"learning curve: {r['curve']}\nevaluation video: {r['video']}\nrun folder: {r['run']}")
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Register ``drp demo``."""
    p = subparsers.add_parser("demo", help="short fine-tuning run from the shipped weights")
    p.add_argument("--out", default="runs/demo", help="output folder")
    p.add_argument("--steps", type=int, default=DEMO_STEPS, help="env steps in all")
    p.add_argument("--episodes", type=int, default=DEMO_EPISODES,
                   help="evaluation episodes per policy")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run)
