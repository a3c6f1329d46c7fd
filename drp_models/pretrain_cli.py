"""``drp pretrain`` (and ``python -m drp_models.pretrain``): the command line of pre-training.

``drp pretrain --preset small --data PATH --steps N --logdir DIR`` runs
:func:`drp_models.pretrain.pretrain`; bad input is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import types
import typing
from collections.abc import Sequence
from typing import Any

from drp_models.config import ModelConfig, get_preset
from drp_models.pretrain import pretrain
from drp_models.pretrain_config import ABLATIONS, SCHEDULES, PretrainConfig, apply_ablation
from drp_models.runtime.command_errors import report, report_interrupt, user_error_message
from drp_models.runtime.device import parse_device


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _typed_value(key: str, text: str, kind: Any) -> Any:
    """``text`` parsed as JSON and checked against the field's type (int, float, bool, str)."""
    value = _parse_value(text)
    kinds = typing.get_args(kind) if isinstance(kind, types.UnionType) else (kind,)
    if value is None and type(None) in kinds:
        return None
    if bool in kinds and isinstance(value, bool):
        return value
    if int in kinds and isinstance(value, int) and not isinstance(value, bool):
        return value
    if float in kinds and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if str in kinds and isinstance(value, str):
        return value
    names = " or ".join(getattr(k, "__name__", str(k)) for k in kinds)
    raise ValueError(f"--set {key}={text}: expected {names}, got {type(value).__name__} "
                     f"{value!r}")


def apply_overrides(cfg: ModelConfig, assignments: Sequence[str]) -> ModelConfig:
    """Apply ``section.field=value`` (or ``field=value``) assignments to a model config; a value
    of the wrong type (``rssm.deter=1.5``) or an unknown section or field is a ValueError."""
    for item in assignments:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects key=value, got {item!r}")
        part, _, name = key.rpartition(".")
        if part not in ("", "dae", "rssm", "image"):
            raise ValueError(f"--set {key}: the section must be dae, rssm or image")
        target = getattr(cfg, part) if part else cfg
        hints = typing.get_type_hints(type(target))
        fields = {f.name for f in dataclasses.fields(target)
                  if not dataclasses.is_dataclass(hints.get(f.name))}
        if name not in fields:
            raise ValueError(f"--set {key}: unknown field; {part or 'model'} fields: "
                             f"{', '.join(sorted(fields))}")
        new = dataclasses.replace(target, **{name: _typed_value(key, text, hints[name])})
        cfg = dataclasses.replace(cfg, **{part: new}) if part else new
    return cfg


def config_from_args(args: argparse.Namespace) -> PretrainConfig:
    """The PretrainConfig an argparse namespace of `add_command`'s parser describes."""
    model = get_preset(args.preset)
    for name in args.ablation or []:
        model = apply_ablation(model, name)
    model = apply_overrides(model, args.set or [])
    defaults = PretrainConfig()
    return PretrainConfig(
        preset=args.preset, model=model, data=args.data, cache_dir=args.cache_dir,
        seq_len=args.seq_len, batch_size=args.batch_size, lr=args.lr, steps=args.steps,
        schedule=args.schedule, deconstruct_fraction=args.deconstruct_fraction,
        log_every=args.log_every, save_every=args.save_every, seed=args.seed,
        amp=not args.no_amp, device=args.device, progress=not args.quiet,
        adam_eps=defaults.adam_eps, grad_clip=defaults.grad_clip,
        decode_fraction=args.decode_fraction,
    )


def _run(args: argparse.Namespace) -> int:
    """``drp pretrain``: bad input (config, data, logdir, device), a run folder in use, an
    unreadable checkpoint, a full disk are one line on stderr and exit code 2; SIGINT / SIGTERM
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
    d = PretrainConfig()
    parser.add_argument("--preset", default=d.preset, choices=("small", "paper"))
    parser.add_argument("--data", required=True,
                        help="video corpus (extracted first, into --cache-dir) or extract cache")
    parser.add_argument("--logdir", required=True, help="run folder (re-use it to resume)")
    parser.add_argument("--steps", type=int, default=d.steps, help="training iterations")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch")
    parser.add_argument("--seq-len", type=int, default=d.seq_len, help="clip length T")
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--schedule", default=d.schedule, choices=SCHEDULES)
    parser.add_argument("--deconstruct-fraction", type=float, default=d.deconstruct_fraction)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--ablation", action="append", choices=sorted(ABLATIONS),
                        help="paper ablation (repeatable)")
    parser.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                        help="override a model config field, e.g. dae.dim=32 (repeatable)")
    parser.add_argument("--cache-dir", default=None, help="atomic-action cache for raw videos")
    parser.add_argument("--log-every", type=int, default=d.log_every)
    parser.add_argument("--save-every", type=int, default=d.save_every)
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    parser.add_argument("--decode-fraction", type=float, default=d.decode_fraction,
                        help="fraction of each clip's frames decoded for L_dyn's image term")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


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
    parser = argparse.ArgumentParser(prog="python -m drp_models.pretrain",
                                     description="Pre-train the DAE and the latent dynamics "
                                     "model on videos (Algorithm 1).")
    _add_arguments(parser)
    return _run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
