"""Pre-training throughput and memory: seconds per `drp pretrain` update (Algorithm 1).

For a model preset and batch size, a ``DRPModel`` is trained on synthetic clips with the shapes
`ClipSampler.sample` returns (pixels uint8 [B, T, 64, 64, 3], atomic_flow [B, T, K, P, P, 2],
...) as the loop of ``drp_models.pretrain`` does it: ``DRPModel.losses`` of the stage,
gradient clipping, Adam (the tree's autocast: bf16 on CUDA, and on CPU with ``cpu_bf16``).
The data pipeline is left out (`ClipSampler.sample` costs well under a millisecond).
Stages: ``deconstruct`` (L_MAE, Eq. 5), ``recompose`` (L_dyn, Eq. 6, through a^agg into the
DAE) and ``joint``. A `drp pretrain` run's sequential schedule spends ``deconstruct_fraction``
of its steps on the first stage and the rest on the second, so its mean step is the mix of the
two: with both stages timed, a ``schedule`` row prints it for each ``--deconstruct-fraction``
(default the field's, 0.5; the shipped weights were trained at 1/6: ``0.5 0.16667`` prints
both). Side by side, the row is formed in each round from that round's two stage figures, and
its speed-up is the median over rounds.
Each measurement runs in a fresh process.

``--baseline-ref REF`` times REF (checked out into a temporary worktree) and this tree in
turns, ``--rounds`` rounds, and prints every round and the median speed-up. ``--set
key=value`` sets PretrainConfig fields of this tree (e.g. ``decode_fraction=0.25``).

Run::

    python benchmarks/pretrain_throughput.py --presets small --device cpu
    python benchmarks/pretrain_throughput.py --presets small --device cpu --baseline-ref 18b905d
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from side_by_side import (  # noqa: E402
    ROOT,
    alternate,
    checkout,
    peak_rss_mib,
    print_round,
    run_worker,
    summarize,
    use_tree,
)

STAGES = {"deconstruct": ("deconstruct",), "recompose": ("recompose",),
          "joint": ("deconstruct", "recompose")}


def synthetic_batch(cfg, batch_size: int, seq_len: int, device):
    """Random clips with the shapes and dtypes `ClipSampler.sample` returns."""
    import torch

    g = torch.Generator().manual_seed(0)
    k, p, s = cfg.dae.num_points, cfg.dae.patch_size, cfg.image.image_size
    mask = torch.ones(batch_size, seq_len, k, dtype=torch.bool)
    mask[:, 0] = 0.0
    is_first = torch.zeros(batch_size, seq_len, dtype=torch.bool)
    is_first[:, 0] = True
    batch = {
        "pixels": torch.randint(0, 256, (batch_size, seq_len, s, s, 3), generator=g,
                                dtype=torch.uint8),
        "atomic_flow": 2.0 * torch.randn(batch_size, seq_len, k, p, p, 2, generator=g),
        "atomic_coords": torch.rand(batch_size, seq_len, k, 2, generator=g),
        "atomic_mask": mask,
        "is_first": is_first,
    }
    return {key: value.to(device) for key, value in batch.items()}


def worker(args: argparse.Namespace) -> dict:
    """Time one preset / batch / stage with the code of ``args.worker_tree``."""
    use_tree(args.worker_tree)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from drp_models.config import get_preset
    from drp_models.model import DRPModel

    try:  # the modules of this tree (they moved in the drp_models split)
        from drp_models.pretrain_config import PretrainConfig
        from drp_models.runtime.device import autocast, default_device
    except ImportError:
        from drp_models.device import autocast, default_device

        from drp_models.pretrain import PretrainConfig

    cfg = PretrainConfig()  # this tree's defaults (+ --set, read by the fields' types)
    section = getattr(cfg, "performance", None)  # older trees hold its switches at the top
    if args.set:
        from drp_models.overrides import override, parse_assignments

        assignments = parse_assignments(args.set)
        if section is not None:  # --set amp=false names the section's field in this tree
            assignments = {(f"performance.{k}" if hasattr(section, k) else k): v
                           for k, v in assignments.items()}
        cfg = override(cfg, assignments)
    speed = getattr(cfg, "performance", cfg)
    device = torch.device(args.device) if args.device else default_device()
    if getattr(speed, "keep_freed_memory", False):  # as drp pretrain does
        from drp_models.runtime.allocator import keep_freed_memory

        keep_freed_memory(device)
    torch.manual_seed(0)
    model_cfg = get_preset(args.preset)
    model = DRPModel(model_cfg).to(device).train()
    if hasattr(speed, "inplace_activations"):  # as drp pretrain does
        from drp_models.runtime.inplace import inplace_activations

        inplace_activations(model, speed.inplace_activations)
    try:  # the optimizer `drp pretrain` builds in this tree
        from drp_models.optim import adam

        optimizer = adam(model.parameters(), cfg.lr, cfg.adam_eps, speed.fused_adam)
    except ImportError:
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
    extra = {"decode_fraction": cfg.decode_fraction} if hasattr(cfg, "decode_fraction") else {}
    masking = torch.Generator(device=device).manual_seed(0)
    batch = synthetic_batch(model_cfg, args.batch_size, args.seq_len, device)
    if hasattr(cfg, "autocast"):  # this tree's precision (amp, cpu_bf16)
        amp = cfg.autocast(device)
    else:
        amp = autocast(device) if speed.amp else contextlib.nullcontext()
    stages = STAGES[args.stage]

    def update() -> None:
        with amp:
            loss, _ = model.losses(batch, generator=masking, stages=stages, **extra)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    try:
        for _ in range(args.warmup):
            update()
        sync()
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        start = time.perf_counter()
        for _ in range(args.steps):
            update()
        sync()
    except RuntimeError as err:
        if "out of memory" not in str(err).lower():
            raise
        return {"oom": str(err).splitlines()[0]}
    seconds = (time.perf_counter() - start) / args.steps
    result = {"s_per_update": seconds, "clips_per_s": args.batch_size / seconds,
              "device": str(device), "threads": torch.get_num_threads(),
              "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
              "peak_rss_mib": peak_rss_mib()}
    if device.type == "cuda":
        result["peak_cuda_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
        result["gpu"] = torch.cuda.get_device_name(device)
    return result


def _worker_args(args, preset: str, batch: int, stage: str, with_set: bool) -> list[str]:
    out = ["--preset", preset, "--batch-size", str(batch), "--stage", stage,
           "--seq-len", str(args.seq_len), "--steps", str(args.steps),
           "--warmup", str(args.warmup)]
    if args.device:
        out += ["--device", args.device]
    if args.threads:
        out += ["--threads", str(args.threads)]
    for pair in (args.set or []) if with_set else []:
        out += ["--set", pair]
    return out


def schedule_row(results: dict[str, dict], case: str, fraction: float | None) -> dict | None:
    """The mean step of a sequential `drp pretrain` schedule, ``fraction`` of it Deconstruct
    steps, from the two stages' results of ``case`` (printed; None unless both were timed
    and fit in memory). Side by side: the mix of each round's figures, and their median
    ratio."""
    dec, rec = results.get(f"{case} deconstruct"), results.get(f"{case} recompose")
    if dec is None or rec is None or "oom" in dec or "oom" in rec:
        return None
    if fraction is None:
        from drp_models.pretrain_config import PretrainConfig

        fraction = PretrainConfig().deconstruct_fraction
    if not 0.0 <= fraction <= 1.0:
        raise SystemExit(f"--deconstruct-fraction must be in [0, 1], got {fraction}")

    def mix(d: float, r: float) -> float:
        return fraction * d + (1.0 - fraction) * r

    label = f"{case} schedule ({fraction:.3g} deconstruct)"
    if "baseline_rounds_s" not in dec:
        seconds = mix(dec["s_per_update"], rec["s_per_update"])
        print(f"{label:<28} {seconds:9.3f} {int(case.split()[-1]) / seconds:8.1f}", flush=True)
        return {"s_per_update": seconds, "deconstruct_fraction": fraction}
    olds = [mix(d, r) for d, r in zip(dec["baseline_rounds_s"], rec["baseline_rounds_s"],
                                      strict=True)]
    news = [mix(d, r) for d, r in zip(dec["new_rounds_s"], rec["new_rounds_s"], strict=True)]
    for i, (o, n) in enumerate(zip(olds, news, strict=True)):
        print_round(label, i, o, n)
    return {**summarize(label, olds, news), "deconstruct_fraction": fraction}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["small"])
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[16])
    parser.add_argument("--stages", nargs="+", default=["deconstruct", "recompose"],
                        choices=sorted(STAGES))
    parser.add_argument("--seq-len", type=int, default=25, help="clip length T (Table 5: 25)")
    parser.add_argument("--steps", type=int, default=5, help="timed updates per measurement")
    parser.add_argument("--warmup", type=int, default=1, help="untimed updates first")
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="PretrainConfig field of this tree (repeatable)")
    parser.add_argument("--deconstruct-fraction", type=float, nargs="+", default=[None],
                        help="the schedule rows' shares of Deconstruct steps, one row each "
                             "(default: PretrainConfig's)")
    parser.add_argument("--baseline-ref", default=None, help="git ref to time side by side")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--worker-tree", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--preset", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--batch-size", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--stage", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker_tree:
        print(json.dumps(worker(args)), flush=True)
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")
    script = Path(__file__).resolve()
    command = "python " + shlex.join([f"benchmarks/{script.name}",
                                      *(argv if argv is not None else sys.argv[1:])])
    results: dict[str, dict] = {}
    cases = [(p, b, s) for p in args.presets for b in args.batch_sizes for s in args.stages]
    if args.baseline_ref:
        with checkout(args.baseline_ref) as base:
            for p, b, s in cases:
                name = f"{p} batch {b} {s}"
                print(f"{name}: {args.baseline_ref} against this tree", flush=True)
                results[name] = alternate(
                    args.rounds,
                    lambda p=p, b=b, s=s: run_worker(script, base,
                                                     _worker_args(args, p, b, s, False),
                                                     args.threads),
                    lambda p=p, b=b, s=s: run_worker(script, ROOT,
                                                     _worker_args(args, p, b, s, True),
                                                     args.threads),
                    "s_per_update", name)
    else:
        print(f"{'case':<28} {'s/update':>9} {'clips/s':>8} {'peak RSS MiB':>13} "
              f"{'peak CUDA GiB':>14}")
        for p, b, s in cases:
            name = f"{p} batch {b} {s}"
            r = run_worker(script, ROOT, _worker_args(args, p, b, s, True), args.threads)
            results[name] = r
            if "oom" in r:
                print(f"{name:<28} OOM")
                continue
            cuda = f"{r['peak_cuda_gib']:14.2f}" if "peak_cuda_gib" in r else f"{'-':>14}"
            print(f"{name:<28} {r['s_per_update']:9.3f} {r['clips_per_s']:8.1f} "
                  f"{r['peak_rss_mib']:13.0f} {cuda}", flush=True)
    for p in args.presets:
        for b in args.batch_sizes:
            for fraction in args.deconstruct_fraction:
                row = schedule_row(results, f"{p} batch {b}", fraction)
                if row is not None:
                    results[f"{p} batch {b} schedule {row['deconstruct_fraction']:.3g}"] = row
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    print(f"command: {command}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
