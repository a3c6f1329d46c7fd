"""Does fine-tuning learn, and does pre-training help? Variants at one budget vs a random policy.

Every (task, variant, seed) is one ``drp finetune`` run (a subprocess; ``--jobs`` of them in
parallel, one torch thread each by default) with the same budget, the same episode length and
the same evaluation episodes: the final evaluation of seed s uses the episode seeds
1_000_000 + s .. (``Finetuner.evaluate``), and a uniform random policy is scored on exactly
those episodes. The score is the success rate on Meta-World (an episode succeeds if any step
does) and the mean return on DMCR; both are printed.

Reported as the field does (Agarwal et al., 2021): per task and variant, the interquartile mean
(IQM) over seeds of the final score and of the evaluation curve's area (its mean over the env
steps), each with a 95% stratified bootstrap confidence interval from ``rliable``, beside the
per-seed scores; 5 seeds by default, 20 final evaluation episodes.

Output (``--logdir``, default runs/learning): one run folder per (task, variant, seed),
``results.json`` (every number below), ``results.md`` (the tables) and ``<task>.png`` (the
evaluation curves: mean over seeds with a min-max band per variant, the random policy as a
dashed line). A run folder that already holds a finished run of the same settings is reused
(``drp finetune`` resumes it and has nothing left to do), so an interrupted benchmark can be
restarted with the same command; its final evaluation is stored in the run folder
(``benchmark_eval.json``) and read back by later calls with the same budget and evaluation
settings instead of being recomputed. The wall-time column counts only runs trained by the call
that stored them ("-" for runs an earlier call had finished).

Pre-trained weights: each variant loads the shipped weights it is defined with
(``agents.model.variants``: ``drp`` drp-small-sim, ``ipv`` ipv-small-sim, ...); ``--pretrained
VARIANT=PATH`` replaces them.

Run::

    python benchmarks/learning.py --variants drp,scratch,ipv --tasks DRP/Reach-v0 --seeds 3
    python benchmarks/learning.py --variants all --tasks DRP/Reach-v0 --seeds 3

With more than two variants, ``results.md`` also holds the ablation comparison: every variant
against ``drp`` on the seeds both have, beside what the paper reports for it
(``benchmarks/paper_reference.py``; the paper trains 64 (Meta-World) to 255 (DMCR) times
longer and pre-trains on SSV2, so its numbers show directions only). Variants whose run failed
(a bundle that is not shipped stops at once) are listed as not run.
``--only-existing`` starts nothing and tabulates the finished runs of the grid, so seeds can be
added to some variants only and the whole table written from what is on disk.
"""

from __future__ import annotations

import argparse
import json
import os
import re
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
    return env_id.split("/")[-1].rsplit("-v", 1)[0]


def run_dir(args: argparse.Namespace, task: str, variant: str, seed: int) -> Path:
    return Path(args.logdir) / task_name(task) / f"{variant}-seed{seed}"


def weights_for(args: argparse.Namespace, variant: str) -> str | None:
    from agents.model.variants import get_variant

    v = get_variant(variant)
    if not v.pretrained:
        return None
    return args.pretrained.get(variant, v.weights)


def finished(args: argparse.Namespace, task: str, variant: str, seed: int) -> bool:
    """The run folder holds a checkpoint at (or past) the budget: rerunning only re-evaluates."""
    from drp_models.runtime.checkpoint import list_checkpoints

    found = list_checkpoints(run_dir(args, task, variant, seed))
    return bool(found) and found[-1][0] >= args.steps


def finetune_command(args: argparse.Namespace, task: str, variant: str, seed: int) -> list[str]:
    """The ``drp finetune`` command line of one run."""
    from drp_models.runtime.checkpoint import list_checkpoints

    cmd = [sys.executable, "-m", "agents.apps.cli", "finetune", "--env", task, "--variant", variant,
           "--steps", str(args.steps), "--seed", str(seed),
           "--logdir", str(run_dir(args, task, variant, seed)), "--preset", args.preset,
           "--eval-episodes", str(args.eval_episodes), "--quiet"]
    weights = weights_for(args, variant)
    # a run folder with a checkpoint resumes with the weights it was started from
    if weights and not list_checkpoints(run_dir(args, task, variant, seed)):
        cmd += ["--pretrained", weights]
    overrides = {"prefill": args.prefill, "eval_every": args.eval_every,
                 "eval_episodes": args.eval_episodes, "checkpoint_every": args.steps,
                 "log_every": 500, "eval_video": False,
                 "episode_steps": args.episode_steps, "eval_episode_steps": args.episode_steps}
    for key, value in overrides.items():
        cmd += ["--set", f"{key}={value}"]
    for pair in args.set or []:
        cmd += ["--set", pair]
    return cmd


EVAL_FILE = "benchmark_eval.json"


def _eval_key(args: argparse.Namespace) -> dict:
    return {"steps": args.steps, "eval_episodes": args.eval_episodes,
            "episode_steps": args.episode_steps}


def cached_result(args: argparse.Namespace, task: str, variant: str, seed: int) -> dict | None:
    """The final evaluation an earlier call stored for this finished run, if made with the same
    budget and evaluation settings (``None``: the run must be started or re-evaluated)."""
    path = run_dir(args, task, variant, seed) / EVAL_FILE
    if not finished(args, task, variant, seed) or not path.is_file():
        return None
    stored = json.loads(path.read_text())
    return stored["result"] if stored.get("key") == _eval_key(args) else None


def run_one(args: argparse.Namespace, task: str, variant: str, seed: int) -> dict:
    """One fine-tuning run in a subprocess; its final evaluation and wall time. A finished run
    whose evaluation is stored in its folder (``benchmark_eval.json``) is read, not rerun."""
    cached = cached_result(args, task, variant, seed)
    if cached is not None:
        print(f"  stored: {task} {variant} seed {seed}: score {cached['score']:.3f}, return "
              f"{np.mean(cached['returns']):.1f}", flush=True)
        return cached
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MUJOCO_GL="egl",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = finetune_command(args, task, variant, seed)
    trained_here = not finished(args, task, variant, seed)  # else the wall is an evaluation's
    start = time.time()
    key = {"task": task, "variant": variant, "seed": seed}
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=args.run_timeout)
    except subprocess.TimeoutExpired:
        return {**key, "error": f"timed out after {args.run_timeout} s"}
    wall = time.time() - start if trained_here else None
    if proc.returncode != 0:
        return {**key, "error": f"exit {proc.returncode}: {proc.stderr.strip()[-1500:]}"}
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    result = json.loads(lines[-1])
    config = json.loads((run_dir(args, task, variant, seed) / "config.json").read_text())
    done = re.search(r"after (\d+) steps \((\d+) updates\)", proc.stdout)
    env_steps, updates = (int(done.group(1)), int(done.group(2))) if done else (None, None)
    print(f"  done: {task} {variant} seed {seed}: score {result['score']:.3f}, return "
          f"{np.mean(result['returns']):.1f} ({time.time() - start:.0f} s)", flush=True)
    out = {**key, **result, "wall_s": wall, "updates": updates, "env_steps": env_steps,
           "config": config.get("finetune", {})}
    (run_dir(args, task, variant, seed) / EVAL_FILE).write_text(
        json.dumps({"key": _eval_key(args), "result": out}, indent=1) + "\n")
    return out


def random_baseline(args: argparse.Namespace, task: str, seed: int) -> dict:
    """A uniform random policy on the episodes the final evaluation of ``seed`` uses."""
    import drp_envs  # noqa: F401
    from agents.run.driver import make_env
    from agents.run.evaluation import random_policy, run_episodes

    env = make_env(task, max_episode_steps=args.episode_steps)
    try:
        return run_episodes(env, random_policy(env.action_space, seed), args.eval_episodes,
                            seed=seed + 1_000_000)
    finally:
        env.close()


def _mean_std(values: list[float]) -> str:
    arr = np.asarray(values, float)
    return f"{arr.mean():.3f} +- {arr.std():.3f}" if len(arr) else "-"


def summarize(task: str, runs: list[dict], randoms: dict[int, dict]) -> tuple[str, dict]:
    """The markdown table of one task and its numbers."""
    metaworld = any(r.get("success_rate") is not None for r in runs)
    numbers: dict[str, dict] = {}
    header = ("| variant | per-seed return | mean return | "
              + ("per-seed success | success rate | " if metaworld else "")
              + "env steps | updates | wall min / run |")
    rows = [header, "|" + "---|" * (header.count("|") - 1)]
    groups: dict[str, list[dict]] = {}
    for r in runs:
        groups.setdefault(r["variant"], []).append(r)
    for variant, rs in list(groups.items()) + [("random policy", None)]:
        if rs is None:
            rs = [{"seed": s, **randoms[s]} for s in sorted(randoms)]
        rs = sorted(rs, key=lambda r: r["seed"])
        rets = [float(np.mean(r["returns"])) for r in rs]
        entry = {"seeds": [r["seed"] for r in rs], "returns": rets,
                 "mean_return": float(np.mean(rets)), "std_return": float(np.std(rets))}
        cells = [variant, " / ".join(f"{x:.1f}" for x in rets),
                 f"{np.mean(rets):.1f} +- {np.std(rets):.1f}"]
        if metaworld:
            succ = [float(r.get("success_rate") or 0.0) for r in rs]
            entry.update(successes=succ, mean_success=float(np.mean(succ)))
            cells += [" / ".join(f"{x:.1f}" for x in succ), f"{np.mean(succ):.2f}"]
        if variant == "random policy":
            cells += ["-", "-", "-"]
        else:
            walls = [r["wall_s"] for r in rs if r.get("wall_s") is not None]
            cells += [str(rs[0]["env_steps"]), str(int(rs[0]["updates"] or 0)),
                      f"{np.mean(walls) / 60:.1f}" if walls else "-"]
            entry.update(wall_s=walls, updates=rs[0]["updates"])
        rows.append("| " + " | ".join(cells) + " |")
        numbers[variant] = entry
    return "\n".join(rows), numbers


BOOTSTRAP_REPS = 50_000  # rliable's default for its interval estimates


def curve_area(args: argparse.Namespace, task: str, variant: str, seed: int, metric: str
               ) -> float | None:
    """The area under a run's evaluation curve divided by its span of env steps (a mean score
    over training: 1.0 for a run at success rate 1 from its first evaluation); None without
    two evaluations."""
    from agents.apps.plotting import run_curve

    x, y = run_curve(run_dir(args, task, variant, seed), metric)
    if len(x) < 2:
        return None
    return float(np.sum((y[1:] + y[:-1]) / 2 * np.diff(x)) / (x[-1] - x[0]))


def interval_table(args: argparse.Namespace, task: str, runs: list[dict],
                   randoms: dict[int, dict], reps: int = BOOTSTRAP_REPS) -> tuple[str, dict]:
    """Per variant the interquartile mean of the final score and of the curve's area over
    seeds, each with a 95% stratified bootstrap confidence interval (``rliable``), beside the
    per-seed scores. The score is the success rate on Meta-World, the mean return on DMCR."""
    from rliable import library as rly
    from rliable import metrics

    metaworld = any(r.get("success_rate") is not None for r in runs)
    score_key, metric = (("success_rate", "eval/success_rate") if metaworld
                         else ("return", "eval/return"))

    def score(r: dict) -> float:
        return float(r.get("success_rate") or 0.0) if metaworld else float(np.mean(r["returns"]))

    groups: dict[str, list[dict]] = {}
    for r in sorted(runs, key=lambda r: r["seed"]):
        groups.setdefault(r["variant"], []).append(r)
    finals = {v: np.array([[score(r)] for r in rs]) for v, rs in groups.items()}
    finals["random policy"] = np.array([[score(randoms[s])] for s in sorted(randoms)])
    areas = {}
    for v, rs in groups.items():
        vals = [curve_area(args, task, v, r["seed"], metric) for r in rs]
        if all(a is not None for a in vals):
            areas[v] = np.array([[a] for a in vals])

    def iqm(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x)])

    estimates = {}
    for name, table in (("final", finals), ("area", areas)):
        if table:
            point, ci = rly.get_interval_estimates(table, iqm, reps=reps)
            estimates[name] = {v: (float(point[v][0]), float(ci[v][0][0]), float(ci[v][1][0]))
                               for v in table}
    header = (f"| variant | seeds | final {score_key}: IQM [95% CI] | per seed | "
              f"curve area: IQM [95% CI] |")
    rows = [header, "|---|---|---|---|---|"]
    numbers: dict[str, dict] = {}
    for v, table in finals.items():
        point, lo, hi = estimates["final"][v]
        area = estimates.get("area", {}).get(v)
        digits = 2 if metaworld else 1
        cells = [v, str(len(table)), f"{point:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]",
                 " / ".join(f"{x:.{digits}f}" for x in table[:, 0]),
                 "-" if area is None else f"{area[0]:.{digits}f} [{area[1]:.{digits}f}, "
                                          f"{area[2]:.{digits}f}]"]
        rows.append("| " + " | ".join(cells) + " |")
        numbers[v] = {"score": score_key, "per_seed": table[:, 0].tolist(),
                      "iqm": point, "ci95": [lo, hi],
                      **({"area_iqm": area[0], "area_ci95": [area[1], area[2]],
                          "area_per_seed": areas[v][:, 0].tolist()} if area else {})}
    return "\n".join(rows), numbers


def ablation_table(task: str, numbers: dict[str, dict], missing: list[str]) -> str:
    """Every variant against ``drp`` at this budget, with what the paper reports beside it.

    The difference to ``drp`` is paired: the mean over the seeds both have of (variant - drp),
    each seed's runs being evaluated on the same episodes.
    ``numbers`` is :func:`summarize`'s; ``missing`` lists variants that were asked for but have no
    run (e.g. their pre-trained bundle is not shipped). The paper's figures come from its full
    budget (``benchmarks.paper_reference``): they show the direction of each ablation only."""
    from benchmarks.paper_reference import paper_cell, paper_label

    metaworld = any("mean_success" in n for n in numbers.values())
    ref = numbers.get("drp")
    header = ("| variant | paper row | seeds | mean return | vs drp on the same seeds (n) | "
              + ("success rate | " if metaworld else "")
              + "paper (DMCR Walker Run / Hopper Stand at 1.02M steps, or its finding) |")
    rows = [header, "|" + "---|" * (header.count("|") - 1)]
    for variant, n in numbers.items():
        if variant == "random policy":
            continue
        shared = [] if ref is None or variant == "drp" else [
            s for s in n["seeds"] if s in ref["seeds"]]
        if shared:  # paired: the same seeds, hence the same evaluation episodes
            mine = dict(zip(n["seeds"], n["returns"], strict=True))
            drp = dict(zip(ref["seeds"], ref["returns"], strict=True))
            delta = f"{np.mean([mine[s] - drp[s] for s in shared]):+.1f} ({len(shared)})"
        else:
            delta = "-"
        cells = [variant, paper_label(variant), str(len(n["seeds"])),
                 f"{n['mean_return']:.1f} +- {n['std_return']:.1f}", delta]
        if metaworld:
            cells.append(f"{n.get('mean_success', 0.0):.2f}")
        cells.append(paper_cell(variant))
        rows.append("| " + " | ".join(cells) + " |")
    for variant in missing:
        cells = [variant, paper_label(variant), "0", "not run", "-"] + (["-"] if metaworld else [])
        rows.append("| " + " | ".join(cells + [paper_cell(variant)]) + " |")
    return "\n".join(rows)


def plot_ablation(task: str, numbers: dict[str, dict], out: Path) -> Path:
    """Final return of every variant: a bar at its mean, a dot per seed, drp's mean and the
    random policy's as vertical lines."""
    from drp_models.runtime.figures import pyplot

    plt = pyplot()

    names = [v for v in numbers if v != "random policy"]
    fig, ax = plt.subplots(figsize=(7.0, 0.45 * len(names) + 1.4), dpi=120)
    ys = np.arange(len(names))[::-1]
    ax.barh(ys, [numbers[v]["mean_return"] for v in names], color="tab:blue", alpha=0.35)
    for y, v in zip(ys, names, strict=True):
        ax.plot(numbers[v]["returns"], [y] * len(numbers[v]["returns"]), "o", color="tab:blue",
                ms=4)
    if "drp" in numbers:
        ax.axvline(numbers["drp"]["mean_return"], color="tab:blue", lw=1, label="drp mean")
    if "random policy" in numbers:
        ax.axvline(numbers["random policy"]["mean_return"], color="gray", ls="--",
                   label="random policy")
    ax.set_yticks(ys, [f"{v} ({len(numbers[v]['seeds'])})" for v in names])
    ax.set_xlabel("final evaluation return (bar: mean over seeds; dots: seeds)")
    ax.set_title(f"{task}: every variant at one budget", fontsize="medium")
    ax.grid(axis="x", alpha=0.3)
    # below the axes, so that it never hides a seed's dot
    ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2,
              frameon=False)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_task(args: argparse.Namespace, task: str, variants: list[str], seeds: list[int],
              randoms: dict[int, dict], out: Path) -> Path:
    """Evaluation curves of one task: mean over seeds, min-max band, random policy dashed."""
    from agents.apps.plotting import aggregate, run_curve
    from drp_models.runtime.figures import pyplot

    plt = pyplot()

    metaworld = any(r.get("success_rate") is not None for r in randoms.values())
    panels = [("eval/return", "mean evaluation return")]
    if metaworld:
        panels.append(("eval/success_rate", "evaluation success rate"))
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.0), dpi=120,
                             squeeze=False)
    for ax, (metric, label) in zip(axes[0], panels, strict=True):
        for variant in variants:
            curves = [run_curve(run_dir(args, task, variant, s), metric) for s in seeds]
            curves = [c for c in curves if len(c[0])]
            if not curves:
                continue
            stats = aggregate(curves)
            (line,) = ax.plot(stats["x"], stats["mean"], marker="o", ms=3,
                              label=f"{variant} ({len(curves)} seeds)")
            if len(curves) > 1:
                ax.fill_between(stats["x"], stats["min"], stats["max"], alpha=0.18,
                                color=line.get_color(), lw=0)
        key = "success_rate" if metric.endswith("success_rate") else "returns"
        values = [np.mean(r[key]) if key == "returns" else (r[key] or 0.0)
                  for r in randoms.values()]
        ax.axhline(float(np.mean(values)), color="gray", ls="--", label="random policy")
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle(f"{task}: {args.steps} env steps, {args.episode_steps}-step episodes")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    from agents.model.variants import VARIANTS

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", default="drp,scratch",
                        help=f"comma-separated, or 'all' ({', '.join(VARIANTS)})")
    parser.add_argument("--tasks", default="DRP/Reach-v0", help="comma-separated env ids")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1")
    parser.add_argument("--steps", type=int, default=4000, help="env steps per run")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel processes")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--prefill", type=int, default=1000, help="random steps first")
    parser.add_argument("--episode-steps", type=int, default=150, help="episode length")
    parser.add_argument("--eval-every", type=int, default=1000, help="env steps between evals")
    parser.add_argument("--eval-episodes", type=int, default=20,
                        help="final evaluation episodes (Meta-World: the success rate's)")
    parser.add_argument("--pretrained", action="append", default=[], metavar="VARIANT=PATH",
                        help="weights for a variant instead of its shipped ones (repeatable)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="FinetuneConfig override for every run (repeatable)")
    parser.add_argument("--logdir", default="runs/learning")
    parser.add_argument("--only-existing", action="store_true",
                        help="start no new run: tabulate the finished runs of the grid (their "
                             "stored evaluation, else a re-evaluation), list the rest as not run")
    parser.add_argument("--run-timeout", type=float, default=None,
                        help="give up on a run after this many seconds")
    args = parser.parse_args(argv)
    variants = list(VARIANTS) if args.variants == "all" else [
        v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; valid: {', '.join(VARIANTS)}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        args.pretrained = dict(p.split("=", 1) for p in args.pretrained)
    except ValueError:
        parser.error("--pretrained takes VARIANT=PATH")
    if args.seeds < 1 or args.jobs < 1 or args.steps < 1:
        parser.error("--seeds, --jobs and --steps must be >= 1")
    seeds = list(range(args.seeds))
    command = "python " + shlex.join(["benchmarks/learning.py",
                                      *(argv if argv is not None else sys.argv[1:])])
    jobs = [(t, v, s) for t in tasks for v in variants for s in seeds]
    if args.only_existing:
        jobs = [j for j in jobs if finished(args, *j)]
        if not jobs:
            parser.error(f"--only-existing: no finished run under {args.logdir}")
    print(f"{len(jobs)} runs: {tasks} x {variants} x seeds {seeds}; {args.steps} env steps "
          f"each, {args.jobs} parallel job(s) x {args.threads} thread(s)", flush=True)
    print("one run: " + shlex.join(finetune_command(args, *jobs[0])), flush=True)
    start = time.time()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        runs = list(pool.map(lambda j: run_one(args, *j), jobs))
    total = time.time() - start
    failed = [r for r in runs if "error" in r]
    for r in failed:
        print(f"FAILED {r['task']} {r['variant']} seed {r['seed']}: {r['error']}")
    runs = [r for r in runs if "error" not in r]
    out_dir = Path(args.logdir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = [f"Command: `{command}`", "",
              f"{args.steps} env steps per run ({args.prefill} random prefill), "
              f"{args.episode_steps}-step episodes, final evaluation on {args.eval_episodes} "
              f"episodes (the same episode seeds for every variant and the random policy), "
              f"{args.jobs} parallel run(s) x {args.threads} torch thread(s); total wall time "
              f"{total / 60:.0f} min.", ""]
    numbers: dict[str, dict] = {}
    interval_numbers: dict[str, dict] = {}
    for task in tasks:
        task_runs = [r for r in runs if r["task"] == task]
        if not task_runs:
            continue
        randoms = {s: random_baseline(args, task, s) for s in sorted({r["seed"]
                                                                        for r in task_runs})}
        table, numbers[task] = summarize(task, task_runs, randoms)
        intervals, interval_numbers[task] = interval_table(args, task, task_runs, randoms)
        table = intervals + "\n\n" + table
        png = plot_task(args, task, variants, seeds, randoms, out_dir / f"{task_name(task)}.png")
        report += [f"### {task}", "", table, "", f"Curves: `{png}`", ""]
        print(f"\n{task}\n{table}\ncurves: {png}", flush=True)
        if len(variants) > 2 and "drp" in numbers[task]:
            ran = {r["variant"] for r in task_runs}
            ablation = ablation_table(task, numbers[task], [v for v in variants if v not in ran])
            bars = plot_ablation(task, numbers[task], out_dir / f"{task_name(task)}-ablation.png")
            report += [f"#### {task}: every variant against drp", "", ablation, "",
                       f"Final returns: `{bars}`", ""]
            print(f"\n{ablation}", flush=True)
    (out_dir / "results.md").write_text("\n".join(report) + "\n")
    (out_dir / "results.json").write_text(json.dumps(
        {"command": command, "total_wall_s": total, "numbers": numbers,
         "intervals": interval_numbers, "runs": runs},
        indent=1) + "\n")
    print(f"\ntotal wall time {total / 60:.1f} min; tables: {out_dir / 'results.md'}")
    print(f"command: {command}")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
