"""``python -m drp_models.flow``: build the data, train, evaluate and export the learned flow.

    MUJOCO_GL=egl python -m drp_models.flow data --out data/flow
    python -m drp_models.flow train --data data/flow --run runs/flow --minutes 40
    python -m drp_models.flow evaluate --data data/flow --run runs/flow
    python -m drp_models.flow export --run runs/flow   # -> drp_envs/atomic/weights/flow.onnx

``data`` renders ``train/`` (the corpus's non-target bodies), ``val/`` (non-target bodies held
out of training, :data:`~drp_models.flow.data.VALIDATION_SOURCES`) and ``target/`` (the
evaluation targets, scored only). ``train`` resumes a run folder; ``--steps`` is the planned
total. One thread throughout (``--threads``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DEFAULT_RUN = "runs/flow"


def _data(args: argparse.Namespace) -> int:
    from drp_models.flow.data import (
        build_pairs,
        target_sources,
        training_sources,
        validation_sources,
    )

    out = Path(args.out)
    sources = training_sources()
    if args.sources:
        unknown = sorted(set(args.sources) - {s.name for s in sources})
        if unknown:
            print(f"unknown training sources {unknown}", file=sys.stderr)
            return 2
        sources = tuple(s for s in sources if s.name in args.sources)
    build_pairs(sources, out / "train", args.episodes, args.pairs, args.seed)
    build_pairs(validation_sources(), out / "val", args.eval_episodes, args.pairs, args.seed + 1)
    build_pairs(target_sources(), out / "target", args.eval_episodes, args.pairs, args.seed + 2)
    return 0


def _train(args: argparse.Namespace) -> int:
    from drp_models.flow.data import load_pairs
    from drp_models.flow.net import FlowNetConfig
    from drp_models.flow.train import TrainConfig, train

    data = Path(args.data)
    pairs = load_pairs(sorted((data / "train").glob("*.npz")))
    val = load_pairs(sorted((data / "val").glob("*.npz")))
    net = FlowNetConfig(stride=args.stride, iterations=args.iterations, levels=args.levels,
                        width=args.width, hidden_dim=args.hidden, arch=args.arch)
    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup=args.warmup,
                      foreground_weight=args.fg_weight, seed=args.seed)
    files = sorted(p.stem for p in (data / "train").glob("*.npz"))
    print(f"{len(pairs)} training pairs from {len(files)} sources ({' '.join(files)}), "
          f"{len(val)} validation pairs")
    history = train(args.run, pairs, val, net, cfg, minutes=args.minutes,
                    save_every=args.save_every, val_every=args.val_every)
    last = history["val"][-1] if history["val"] else {}
    print(f"step {history['step'][-1] if history['step'] else 0} after "
          f"{history['seconds'] / 60:.1f} min in all; validation {json.dumps(last)}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from drp_models.flow.evaluate import evaluate_bodies, format_table

    rows = evaluate_bodies(Path(args.data), args.run, args.onnx)
    print(format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def _export(args: argparse.Namespace) -> int:
    from drp_models.flow.export import export_onnx
    from drp_models.flow.train import load_net

    path = export_onnx(load_net(args.run), args.out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drp_models.flow", description=__doc__)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("data", help="render the training, validation and target pairs")
    p.add_argument("--out", default="data/flow")
    p.add_argument("--episodes", type=int, default=50, help="episodes per training source")
    p.add_argument("--eval-episodes", type=int, default=10, help="per validation/target body")
    p.add_argument("--pairs", type=int, default=20, help="pairs per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sources", nargs="+", default=None, metavar="NAME",
                   help="only these training sources (default: every non-target corpus source "
                        "but those of the validation bodies)")
    p.set_defaults(func=_data)
    p = sub.add_parser("train", help="train or resume a run folder")
    p.add_argument("--data", default="data/flow")
    p.add_argument("--run", default=DEFAULT_RUN)
    p.add_argument("--steps", type=int, default=9000, help="planned total steps")
    p.add_argument("--minutes", type=float, default=None, help="bound on this call")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=4e-4)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--fg-weight", type=float, default=1.0)
    p.add_argument("--arch", choices=("raft", "unet"), default="unet",
                   help="the network (drp_models.flow.net; unet ships)")
    p.add_argument("--stride", type=int, default=4)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--width", type=int, default=48)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--save-every", type=int, default=250)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_train)
    p = sub.add_parser("evaluate", help="EPE per held-out body: network, DIS, zero flow")
    p.add_argument("--data", default="data/flow")
    p.add_argument("--run", default=DEFAULT_RUN, help="a run folder (torch)")
    p.add_argument("--onnx", default=None, help="score this ONNX file instead of --run")
    p.add_argument("--json", default=None, help="also write the rows here")
    p.set_defaults(func=_evaluate)
    p = sub.add_parser("export", help="write the run's network as ONNX")
    p.add_argument("--run", default=DEFAULT_RUN)
    p.add_argument("--out", default=str(Path("drp_envs/atomic/weights/flow.onnx")))
    p.set_defaults(func=_export)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(args.threads)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
