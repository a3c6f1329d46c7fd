"""Fine-tuning update throughput and memory: seconds per update (Algorithm 2, lines 10-23).

One update is ``Finetuner.update``: L_MAE^ft on the DAE, L_dyn^ft on the latent dynamics model,
L_action on the ASDM, then imagination (H=15), critic and actor. The replay is filled with real
random-action steps of the environment first; the pre-trained model is randomly initialised at
the preset's size (speed does not depend on the weights). Each measurement runs in a fresh
process, so its peak memory (resident set on CPU, allocated memory on CUDA) is its own.

Settings (``--settings``, comma separated):

    small            small preset, its batch (16 x 32) on DRP/Reach-v0
    small-dmcr       small preset on DRP/WalkerRun-v0 (the ASDM also reads the image embedding)
    paper-dmcr       paper preset, DMCR batch 16 x 50 on DRP/WalkerRun-v0
    paper-metaworld  paper preset, Meta-World batch 50 x 50 on DRP/Reach-v0

``--baseline-ref REF`` checks REF out into a temporary worktree and times it and this tree in
turns (``--rounds`` rounds), printing every round and the median speed-up: the only fair
comparison on a machine whose speed drifts. ``--set key=value`` overrides FinetuneConfig fields
of this tree only (to measure one lever against the defaults).

Run::

    python benchmarks/update_throughput.py --settings small --device cpu
    python benchmarks/update_throughput.py --settings small --device cpu --baseline-ref 18b905d
    python benchmarks/update_throughput.py --settings small --set decode_fraction=1.0
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from side_by_side import (  # noqa: E402
    ROOT,
    alternate,
    checkout,
    peak_rss_mib,
    run_worker,
    use_tree,
)

SETTINGS: dict[str, dict] = {
    "small": {"env": "DRP/Reach-v0", "preset": "small", "overrides": {}},
    "small-dmcr": {"env": "DRP/WalkerRun-v0", "preset": "small", "overrides": {}},
    "paper-dmcr": {"env": "DRP/WalkerRun-v0", "preset": "paper",
                   "overrides": {"batch_size": 16, "seq_len": 50}},
    "paper-metaworld": {"env": "DRP/Reach-v0", "preset": "paper",
                        "overrides": {"batch_size": 50, "seq_len": 50}},
}


# ------------------------------------------------------------------------------ worker side
def _fill_replay(ft, steps: int, seed: int) -> None:
    """Add ``steps`` real random-action steps of the env to ``ft.replay``."""
    import numpy as np

    env = ft.eval_env
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    zeros = np.zeros(ft.action_dim, np.float32)
    ft.replay.add(obs, zeros, 0.0, True, False)
    for _ in range(steps - 1):
        action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        ft.replay.add(obs, action, float(reward), False, bool(terminated))
        if terminated or truncated:
            obs, _ = env.reset()
            ft.replay.add(obs, zeros, 0.0, True, False)


def worker(args: argparse.Namespace) -> dict:
    """Time ``args.updates`` updates of one setting with the code of ``args.worker_tree``."""
    use_tree(args.worker_tree)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from agents import Finetuner  # the same name in older trees (--baseline-ref)
    from drp_models.config import get_preset
    from drp_models.model import DRPModel
    from drp_models.pretrained import save_pretrained

    setting = SETTINGS[args.setting]
    overrides = {**setting["overrides"], **dict(p.split("=", 1) for p in args.set or [])}
    with tempfile.TemporaryDirectory() as tmp:
        source = None
        if args.variant != "scratch":
            torch.manual_seed(0)
            source = str(save_pretrained(DRPModel(get_preset(setting["preset"])),
                                         Path(tmp) / "random"))
        try:
            ft = Finetuner.from_env(setting["env"], pretrained=source, variant=args.variant,
                                    preset=setting["preset"], seed=0, logdir=None,
                                    device=args.device, **overrides)
        except (ValueError, MemoryError) as err:  # e.g. refused for want of memory
            return {"refused": str(err)}
    cfg, dev = ft.config, ft.device

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    try:
        _fill_replay(ft, max(2 * cfg.seq_len, 120), seed=0)
        ft.update()  # warm-up (allocations, cuDNN autotune)
        sync()
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        start = time.perf_counter()
        for _ in range(args.updates):
            ft.update()
        sync()
        elapsed = time.perf_counter() - start
    except RuntimeError as err:
        if "out of memory" not in str(err).lower():
            raise
        return {"oom": str(err).splitlines()[0]}
    finally:
        ft.close()
    result = {"s_per_update": elapsed / args.updates, "batch": f"{cfg.batch_size}x{cfg.seq_len}",
              "device": str(dev), "threads": torch.get_num_threads(),
              "peak_rss_mib": peak_rss_mib()}
    if dev.type == "cuda":
        result["peak_cuda_gib"] = torch.cuda.max_memory_allocated(dev) / 2**30
        result["gpu"] = torch.cuda.get_device_name(dev)
    return result


# -------------------------------------------------------------------------------- main side
def _worker_args(args: argparse.Namespace, setting: str, with_set: bool) -> list[str]:
    out = ["--setting", setting, "--updates", str(args.updates), "--variant", args.variant]
    if args.device:
        out += ["--device", args.device]
    if args.threads:
        out += ["--threads", str(args.threads)]
    for pair in (args.set or []) if with_set else []:
        out += ["--set", pair]
    return out


def _describe(r: dict) -> str:
    if "refused" in r:
        return f"refused: {r['refused']}"
    if "oom" in r:
        return f"OOM: {r['oom']}"
    mem = f"peak RSS {r['peak_rss_mib']:.0f} MiB"
    if "peak_cuda_gib" in r:
        mem += f", peak CUDA {r['peak_cuda_gib']:.2f} GiB ({r['gpu']})"
    return (f"{r['device']:5s} batch {r['batch']:6s} {r['s_per_update']:.3f} s/update "
            f"({1 / r['s_per_update']:.2f} updates/s, {r['threads']} threads), {mem}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--settings", default="small",
                        help=f"comma-separated subset of {list(SETTINGS)}")
    parser.add_argument("--device", default=None, help="cpu, cuda (default: automatic)")
    parser.add_argument("--updates", type=int, default=5, help="timed updates per measurement")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--variant", default="drp")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="FinetuneConfig override for this tree (repeatable)")
    parser.add_argument("--baseline-ref", default=None, help="git ref to time side by side")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--worker-tree", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--setting", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker_tree:
        print(json.dumps(worker(args)), flush=True)
        return 0
    names = [s.strip() for s in args.settings.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETTINGS]
    if unknown:
        parser.error(f"unknown settings {unknown}; choose from {list(SETTINGS)}")
    script = Path(__file__).resolve()
    command = "python " + shlex.join([f"benchmarks/{script.name}",
                                      *(argv if argv is not None else sys.argv[1:])])
    results: dict[str, dict] = {}
    if args.baseline_ref:
        with checkout(args.baseline_ref) as base:
            for name in names:
                print(f"{name}: {args.baseline_ref} against this tree, {args.updates} updates a "
                      f"measurement", flush=True)
                results[name] = alternate(
                    args.rounds,
                    lambda n=name: run_worker(script, base, _worker_args(args, n, False),
                                              args.threads),
                    lambda n=name: run_worker(script, ROOT, _worker_args(args, n, True),
                                              args.threads),
                    "s_per_update", name)
    else:
        for name in names:
            r = run_worker(script, ROOT, _worker_args(args, name, True), args.threads)
            results[name] = r
            print(f"{name:16s} {_describe(r)}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    print(f"command: {command}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
