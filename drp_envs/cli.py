"""The ``drp preview`` subcommand: look at a DRP environment.

``drp preview --env DRP/WalkerRun-v0 --out DIR [--resets N] [--steps N] [--seed S]`` writes
``DIR/first_frames.png`` and ``DIR/episode.mp4`` (see :mod:`drp_envs.preview`). Also runnable
as ``python -m drp_envs.cli preview ...``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from drp_envs.output_paths import folder_problem


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return value


def _preview(args: argparse.Namespace) -> int:
    import gymnasium as gym

    import drp_envs  # registers the DRP ids
    from drp_envs.preview import write_preview

    if args.env not in gym.registry:
        known = ", ".join(drp_envs.ENV_IDS)
        print(f"drp preview: error: unknown env id {args.env!r}; DRP ids: {known}", file=sys.stderr)
        return 2
    problem = folder_problem(args.out)  # before any env is made
    if problem is not None:
        print(f"drp preview: error: --out {problem}", file=sys.stderr)
        return 2
    try:
        paths = write_preview(
            args.env, args.out, num_resets=args.resets, episode_steps=args.steps, seed=args.seed
        )
    except ValueError as err:
        print(f"drp preview: error: {err}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``preview`` subcommand on an argparse subparsers object."""
    parser = subparsers.add_parser(
        "preview",
        help="write first frames (PNG) and a keypoint/flow episode (MP4) of an env",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--env", required=True, help="Gymnasium id, e.g. DRP/WalkerRun-v0")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--resets", type=_positive_int, default=16, help="first frames (16)")
    parser.add_argument("--steps", type=_positive_int, default=100, help="episode steps (100)")
    parser.add_argument("--seed", type=int, default=0, help="seed (0)")
    parser.set_defaults(func=_preview)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drp_envs.cli preview ...``; returns the exit code."""
    parser = argparse.ArgumentParser(prog="drp_envs.cli", description="DRP environment tools")
    add_commands(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
