"""``drp pretrain`` (and ``python -m drp_models.pretrain``): the command line of pre-training.

``drp pretrain --preset small --data PATH --steps N --logdir DIR`` runs
:func:`drp_models.pretrain.pretrain`; bad input is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from drp_models.config import ABLATIONS, apply_ablation, get_preset, preset_names
from drp_models.overrides import add_field_options, field_values, override, parse_assignments
from drp_models.pretrain import pretrain
from drp_models.pretrain_config import SCHEDULES, PretrainConfig, PretrainPerformance
from drp_models.runtime.command_errors import (
    CommandParser,
    one_line_warnings,
    report,
    report_interrupt,
    user_error_message,
)
from drp_models.runtime.device import parse_device


def config_from_args(args: argparse.Namespace) -> PretrainConfig:
    """The PretrainConfig an argparse namespace of `add_command`'s parser describes."""
    model = get_preset(args.preset)
    for name in args.ablation or []:
        model = apply_ablation(model, name)
    model = override(model, parse_assignments(args.set or []))
    return PretrainConfig(**field_values(args, PretrainConfig, skip=("model",)), model=model,
                          performance=PretrainPerformance(**field_values(args,
                                                                         PretrainPerformance)))


def _run(args: argparse.Namespace) -> int:
    """``drp pretrain``: bad input (a config value, data that is not a readable cache or corpus,
    a logdir that is a file, a device), a run folder in use, an unreadable checkpoint, a full
    disk are one line on stderr and exit code 2, before anything is written; SIGINT / SIGTERM
    save a checkpoint and exit with 128 + the signal number."""
    try:
        parse_device(args.device)
        out = pretrain(config_from_args(args), args.logdir)
    except (ValueError, FileNotFoundError) as err:
        return report("pretrain", str(err))
    except KeyboardInterrupt as err:
        return report_interrupt("pretrain", err, f" (run folder {args.logdir})")
    except Exception as err:
        message = user_error_message(err)
        if message is None:
            raise
        return report("pretrain", message)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"pre-trained weights: {out}")
    return 0


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_field_options(parser, PretrainConfig, skip=("model",), required=("data",),
                      choices={"preset": preset_names(), "schedule": SCHEDULES})
    add_field_options(parser.add_argument_group("how the run computes (section performance)"),
                      PretrainPerformance)
    parser.add_argument("--logdir", required=True, help="run folder (re-use it to resume)")
    parser.add_argument("--quiet", dest="progress", action="store_false",
                        help="no progress bar (--no-progress)")
    parser.add_argument("--ablation", action="append", choices=sorted(ABLATIONS),
                        help="paper ablation (repeatable)")
    parser.add_argument("--set", action="append", metavar="[SECTION.]FIELD=VALUE",
                        help="override a model config field, e.g. dae.dim=32 or kl_weight=0.5 "
                        "(repeatable)")


def add_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``drp pretrain`` on an argparse subparsers object."""
    parser = subparsers.add_parser(
        "pretrain", help="pre-train the DAE and latent dynamics model on videos (Algorithm 1)",
        description="Pre-train the DAE and the latent dynamics model on videos (Algorithm 1).",
    )
    _add_arguments(parser)
    parser.set_defaults(func=_run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drp_models.pretrain``: the same arguments as ``drp pretrain``."""
    parser = CommandParser(prog="python -m drp_models.pretrain",
                                     description="Pre-train the DAE and the latent dynamics "
                                     "model on videos (Algorithm 1).")
    _add_arguments(parser)
    args = parser.parse_args(argv)
    with one_line_warnings():
        return _run(args)


if __name__ == "__main__":
    sys.exit(main())
