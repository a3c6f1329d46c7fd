"""The project-wide ``drp`` command line.

Each package's module registers its own subcommands (imported by name below); this module adds
the fine-tuning ones::

    drp preview   ...  (drp_envs.cli)              render an environment and its atomic actions
    drp extract   ...  (drp_models.data.extract)   atomic-action cache of a video corpus
    drp videos    ...  (drp_models.data.sim_videos) a corpus rendered from the simulators
    drp pretrain  ...  (drp_models.pretrain_cli)   Algorithm 1
    drp visualize ...  (drp_models.visualize)      Figures 14-16 of a pre-trained model
    drp demo      ...  (agents.apps.demo)               a short fine-tuning run from shipped weights
    drp finetune --env DRP/Reach-v0 --pretrained PATH --variant drp --steps N --seed S \
                 --logdir DIR [--preset small|paper] [--num-envs N] [--set [section.]field=value]
    drp eval     --checkpoint PATH [--env ID] --episodes 10 [--video out.mp4]
    drp plot     LOGDIR... --out curves.png [--metric eval/score] [--label-by name]

Bad input (an unknown variant or env, a missing checkpoint, an env without atomic actions, an
unknown ``--set`` field or a value outside its range, an output path that is a file or lies under
one) prints one ``drp <command>: error: ...`` line and exits with code 2 before any training and
before anything is written; ``--quiet`` silences progress bars, never errors or warnings.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from agents.apps import demo
from drp_envs import cli as env_commands
from drp_envs.output_paths import file_problem, folder_problem
from drp_models import pretrain_cli, visualize
from drp_models.data import extract, sim_videos
from drp_models.overrides import parse_assignments
from drp_models.runtime.command_errors import (
    CommandParser,
    one_line_warnings,
    report,
    report_interrupt,
    user_error_message,
)


class UsageError(ValueError):
    """Bad command-line input: reported on one line with exit code 2."""


def _fail(command: str, message: str) -> int:
    return report(command, message)


def default_logdir(variant: str, env_id: str, seed: int) -> Path:
    """``runs/<variant>-<task>-seed<S>``, e.g. ``runs/drp-reach-seed0`` (plots group by it)."""
    task = env_id.split("/")[-1].rsplit("-v", 1)[0].lower()
    return Path("runs") / f"{variant}-{task}-seed{seed}"


def _check_env_id(env_id: str) -> None:
    import gymnasium as gym

    import drp_envs  # noqa: F401  (registers the DRP/* ids)
    from drp_envs.registration import ENV_IDS

    if env_id not in gym.registry:
        raise UsageError(f"unknown environment {env_id!r}; DRP environments: {', '.join(ENV_IDS)}")


def _check_folder(option: str, path: str | Path) -> None:
    """An output folder that is a file or lies under one: a UsageError naming it."""
    problem = folder_problem(path)
    if problem is not None:
        raise UsageError(f"{option} {problem}")


def _check_device(name: str | None) -> None:
    from drp_models.runtime.device import parse_device

    try:
        parse_device(name)
    except ValueError as err:
        raise UsageError(f"--device: {err}") from err


def _print_result(result: dict, label: str) -> None:
    score = result["score"]
    extra = (
        f", success rate {result['success_rate']:.3f}"
        if result.get("success_rate") is not None
        else ""
    )
    print(f"{label}: score {score:.3f} over {result['episodes']} episodes{extra}")
    print(json.dumps(result))


# ------------------------------------------------------------------------------------ finetune
def _finetune(args: argparse.Namespace) -> int:
    from agents.model.variants import get_variant

    try:
        variant = get_variant(args.variant or "drp")
        if args.steps < 0:
            raise UsageError(f"--steps must be >= 0, got {args.steps}")
        if args.num_envs is not None and args.num_envs < 1:
            raise UsageError(f"--num-envs must be >= 1, got {args.num_envs}")
        if args.eval_episodes < 1:
            raise UsageError(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
        if args.seed is not None and args.seed < 0:
            raise UsageError(f"--seed must be >= 0, got {args.seed}")
        overrides = parse_assignments(args.set or [])
        _check_env_id(args.env)
        _check_device(args.device)
        seed = 0 if args.seed is None else args.seed
        logdir = Path(args.logdir) if args.logdir else default_logdir(variant.name, args.env,
                                                                       seed)
        _check_folder("--logdir", logdir)
        from agents.model.variants import weights_to_load
        from agents.run.finetuner import Finetuner
        from agents.run.setup import read_weights
        from drp_models.runtime.checkpoint import list_checkpoints

        # a new run starts from --pretrained, else the weights shipped for its variant; a
        # resumed run keeps its own variant and weights
        chosen = (weights_to_load(variant, args.pretrained) if not list_checkpoints(logdir)
                  else args.pretrained)
        # read once, before anything is made: bad weights leave no run folder behind
        pretrained = None if chosen is None else read_weights(chosen)
        finetuner = Finetuner.from_env(
            args.env,
            pretrained=pretrained,
            variant=args.variant,
            preset=args.preset,
            seed=args.seed,
            logdir=logdir,
            num_envs=args.num_envs,
            device=args.device,
            **overrides,
        )
    except (ValueError, FileNotFoundError) as err:  # bad input, found before any training
        return _fail("finetune", str(err))
    from agents.run.checks import no_update_reason

    try:
        if finetuner.env_steps:
            print(f"resuming {logdir} at env step {finetuner.env_steps}")
        for change in finetuner.resume_changes:
            if change["env_step"] == finetuner.env_steps:
                print(f"applied on resume: {change['field']} {change['from']!r} -> "
                      f"{change['to']!r}")
        try:
            finetuner.train(args.steps, progress=not args.quiet)
        except KeyboardInterrupt as err:
            return report_interrupt("finetune", err, f" (env step {finetuner.env_steps}, "
                                    f"run folder {logdir})")
        reason = no_update_reason(finetuner.config, finetuner.env_steps, finetuner.updates)
        if reason is not None:
            print(f"drp finetune: note: {reason}", file=sys.stderr)
        result = finetuner.evaluate(episodes=args.eval_episodes)
    finally:
        finetuner.close()
    ft = finetuner
    _print_result(result, f"{ft.env_id} {ft.variant.name} seed {ft.seed} after {ft.env_steps} "
                  f"steps ({ft.updates} updates)")
    print(f"run folder: {logdir}")
    return 0


def _add_finetune(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "finetune",
        help="fine-tune on an environment (Algorithm 2); re-running on a logdir resumes it",
        description="Fine-tune a Dreamer-style agent on the pre-trained DRP models "
        "(Algorithm 2), evaluate it and print the score. Re-running on the same --logdir "
        "resumes from its latest checkpoint (replay included).",
    )
    parser.add_argument("--env", required=True, help="environment id, e.g. DRP/Reach-v0")
    parser.add_argument("--pretrained", default=None,
                        help="pre-trained folder or shipped name (default: the weights shipped for "
                             "the variant; none for scratch and no-pre)")
    parser.add_argument("--variant", default=None, help="drp (default; a resumed run keeps its "
                        "own), scratch, no-pre, apv, ipv, no-dyn, no-coord-emb, no-temp-emb, "
                        "no-intra, no-inter, global-flow, mlp-adapter")
    parser.add_argument("--steps", type=int, required=True, help="total env steps to train to")
    parser.add_argument("--seed", type=int, default=None,
                        help="default 0 (a resumed run keeps its own)")
    parser.add_argument("--logdir", default=None,
                        help="run folder (default runs/<variant>-<task>-seed<S>)")
    parser.add_argument("--preset", choices=("small", "paper", "tiny"), default=None,
                        help="default small (a resumed run keeps its own)")
    parser.add_argument("--num-envs", type=int, default=None,
                        help="parallel training envs (default 1; a resumed run keeps its own)")
    parser.add_argument("--set", action="append", metavar="[SECTION.]FIELD=VALUE",
                        help="override a FinetuneConfig field, e.g. prefill=1000 or "
                        "rssm.deter=200 (repeatable)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--device", default=None, help="cpu, cuda, ... (default: automatic)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_finetune)


# ---------------------------------------------------------------------------------------- eval
def _env_for(env_id: str, finetuner: object) -> object:
    """The evaluation env ``env_id`` made with the checkpoint's settings (atomic-action K and P,
    evaluation episode length); refused when its actions or pixels differ from the
    checkpoint's."""
    import gymnasium as gym

    from agents.run.driver import make_env

    env = make_env(env_id, finetuner.env_kwargs, finetuner.config.eval_episode_steps)
    actions, space = env.action_space, env.observation_space
    want = finetuner.observation_space["pixels"].shape
    got = (space["pixels"].shape if isinstance(space, gym.spaces.Dict) and "pixels" in space.spaces
           else None)
    problem = None
    if not isinstance(actions, gym.spaces.Box) or actions.shape != (finetuner.action_dim,):
        problem = (f"{env_id!r} has actions {actions}, the checkpoint's policy acts in "
                   f"{finetuner.action_dim} dimensions ({finetuner.env_id!r})")
    elif got != want:
        problem = f"{env_id!r} emits pixels {got}, the checkpoint reads {want}"
    if problem is not None:
        env.close()
        raise UsageError(problem)
    return env


def _eval(args: argparse.Namespace) -> int:
    try:
        if args.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
        if args.checkpoint is None and not args.random:
            raise UsageError("give --checkpoint PATH (or --random for a random policy)")
        if args.random and args.env is None:
            raise UsageError("--random needs --env ID")
        if args.env is not None:
            _check_env_id(args.env)
        _check_device(args.device)
        if not args.random and not Path(args.checkpoint).exists():
            raise UsageError(f"no checkpoint at {args.checkpoint}")
        from agents.run.evaluation import check_video_path, random_policy, run_episodes

        if args.video is not None:  # before the episodes, not after the last one
            check_video_path(args.video, "--video")

        if args.random:
            import gymnasium as gym

            env = gym.make(args.env)
            policy = random_policy(env.action_space, args.seed)
            env.close()
            env_id, label = args.env, f"{args.env} random policy"
        else:
            path = Path(args.checkpoint)
            from agents.run.finetuner import Finetuner

            # The agent alone: no replay is read, nothing in the run folder is changed.
            finetuner = Finetuner.load(path, device=args.device, with_replay=False)
            policy = finetuner.policy()
            # The run's own evaluation env keeps its settings (e.g. eval_episode_steps).
            env_id = finetuner.eval_env
            if args.env is not None and args.env != finetuner.env_id:
                env_id = _env_for(args.env, finetuner)
            label = f"{args.env or finetuner.env_id} {path}"
    except (ValueError, FileNotFoundError) as err:
        return _fail("eval", str(err))
    try:
        result = run_episodes(env_id, policy, episodes=args.episodes, seed=args.seed,
                              video_path=args.video)
    finally:
        if not isinstance(env_id, str):
            env_id.close()
    _print_result(result, label)
    if args.video:
        print(f"video: {args.video}")
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("eval", help="evaluate a fine-tuned checkpoint (actor mode)",
                            description="Run episodes with a checkpoint's policy (or a random "
                            "policy) and print the score: mean return on DMCR, success rate on "
                            "Meta-World.")
    parser.add_argument("--checkpoint", default=None, help="checkpoint file or run folder")
    parser.add_argument("--env", default=None, help="environment id (default: the checkpoint's)")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--video", default=None, help="write the first episode to this mp4")
    parser.add_argument("--random", action="store_true", help="evaluate a random policy")
    parser.add_argument("--device", default=None)
    parser.set_defaults(func=_eval)


# ---------------------------------------------------------------------------------------- plot
def _plot(args: argparse.Namespace) -> int:
    from agents.apps.plotting import plot_runs

    try:
        problem = file_problem(args.out, "curves.png")
        if problem is not None:
            raise UsageError(f"--out {problem}")
        out = plot_runs(args.logdirs, args.out, metric=args.metric, label_by=args.label_by,
                        band=args.band)
    except ValueError as err:
        return _fail("plot", str(err))
    print(f"wrote {out}")  # the path written (with .png added when --out has no suffix)
    return 0


def _add_plot(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plot", help="learning curves (mean and spread over seeds)",
                            description="Plot a metric of metrics.jsonl against env steps, one "
                            "curve per run name without its seed suffix (or per config field).")
    parser.add_argument("logdirs", nargs="+", help="run folders or folders of run folders")
    parser.add_argument("--out", default="curves.png", help="PNG to write")
    parser.add_argument("--metric", default="eval/score")
    parser.add_argument("--label-by", default="name",
                        help="'name' or config key(s), e.g. variant or variant,env_id")
    parser.add_argument("--band", choices=("minmax", "std", "none"), default="minmax")
    parser.set_defaults(func=_plot)


# ------------------------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    """The ``drp`` parser with every package's subcommands registered."""
    parser = CommandParser(
        prog="drp", description="DRP: RL pre-training from videos (Deconstruct-Recompose)."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    env_commands.add_commands(sub)
    extract.add_command(sub)
    sim_videos.add_command(sub)
    pretrain_cli.add_command(sub)
    visualize.add_command(sub)
    demo.add_command(sub)
    _add_finetune(sub)
    _add_eval(sub)
    _add_plot(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``drp`` command; returns the exit code.

    Errors the user can act on, wherever a command meets them (a run folder in use, an
    unreadable file, a full disk, a read-only folder), are one line and exit code 2
    (`drp_models.runtime.command_errors`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        with one_line_warnings():
            code = args.func(args)
    except KeyboardInterrupt as err:
        return report_interrupt(args.command, err)
    except Exception as err:
        message = user_error_message(err)
        if message is None:
            raise
        return report(args.command, message)
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
