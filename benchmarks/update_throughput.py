"""Fine-tuning update throughput: world-model + actor-critic updates per second.

One update is lines 10-23 of Algorithm 2 (``Finetuner.update``): L_MAE^ft on the DAE, L_dyn^ft on
the latent dynamics model, L_action on the ASDM, then imagination (H=15), critic and actor. The
replay is filled with real random-action steps of the environment first; the pre-trained model is
randomly initialised at the preset's size (speed does not depend on the weights) unless
``--pretrained`` is given.

Settings (``--settings``, comma separated):

    small            small preset, its batch (16 x 32) on DRP/Reach-v0
    paper-dmcr       paper preset, DMCR batch 16 x 50 on DRP/WalkerRun-v0
    paper-metaworld  paper preset, Meta-World batch 50 x 50 on DRP/Reach-v0

Run::

    python benchmarks/update_throughput.py                       # every setting, auto device
    python benchmarks/update_throughput.py --device cpu --settings small --updates 10

A setting that runs out of memory is reported as OOM and the others still run.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

SETTINGS: dict[str, dict] = {
    "small": {"env": "DRP/Reach-v0", "preset": "small", "overrides": {}},
    "paper-dmcr": {"env": "DRP/WalkerRun-v0", "preset": "paper",
                   "overrides": {"batch_size": 16, "seq_len": 50}},
    "paper-metaworld": {"env": "DRP/Reach-v0", "preset": "paper",
                        "overrides": {"batch_size": 50, "seq_len": 50}},
}


def _random_pretrained(preset: str, folder: Path) -> Path:
    from drp_models.config import get_preset
    from drp_models.model import DRPModel
    from drp_models.pretrained import save_pretrained

    torch.manual_seed(0)
    return save_pretrained(DRPModel(get_preset(preset)), folder / f"random-{preset}")


def _fill_replay(ft, steps: int, seed: int) -> None:
    """Add ``steps`` real random-action steps of the training env to ``ft.replay``."""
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


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(name: str, device: str | None, updates: int, pretrained: str | None,
          variant: str, tmp: Path) -> dict:
    """Time ``updates`` updates of one setting; returns its figures."""
    from agents.finetuner import Finetuner

    setting = SETTINGS[name]
    source = pretrained
    if source is None and variant != "scratch":
        source = str(_random_pretrained(setting["preset"], tmp))
    ft = Finetuner.from_env(setting["env"], pretrained=source, variant=variant,
                            preset=setting["preset"], seed=0, logdir=None, device=device,
                            **setting["overrides"])
    cfg = ft.config
    dev = ft.device
    try:
        _fill_replay(ft, max(2 * cfg.seq_len, 120), seed=0)
        ft.update()  # warm-up (allocations, cuDNN autotune)
        _sync(dev)
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        start = time.perf_counter()
        for _ in range(updates):
            ft.update()
        _sync(dev)
        elapsed = time.perf_counter() - start
        peak = torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else None
    finally:
        ft.close()
    return {"setting": name, "device": str(dev), "batch": f"{cfg.batch_size}x{cfg.seq_len}",
            "updates": updates, "sec_per_update": elapsed / updates,
            "updates_per_sec": updates / elapsed, "peak_gib": peak}


def _is_oom(err: BaseException) -> bool:
    return isinstance(err, torch.cuda.OutOfMemoryError) or "out of memory" in str(err).lower()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--settings", default=",".join(SETTINGS),
                        help=f"comma-separated subset of {list(SETTINGS)}")
    parser.add_argument("--device", default=None, help="cpu, cuda (default: automatic)")
    parser.add_argument("--updates", type=int, default=None,
                        help="timed updates per setting (default 10 on CUDA, 3 on CPU)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--pretrained", default=None, help="pre-trained folder (default: random)")
    parser.add_argument("--variant", default="drp")
    args = parser.parse_args(argv)
    names = [s.strip() for s in args.settings.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETTINGS]
    if unknown:
        parser.error(f"unknown settings {unknown}; choose from {list(SETTINGS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = (args.device or ("cuda" if torch.cuda.is_available() else "cpu")).startswith("cuda")
    updates = args.updates or (10 if cuda else 3)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"device {args.device or 'auto'}"
          + (f" ({torch.cuda.get_device_name()})" if cuda and torch.cuda.is_available() else ""))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            try:
                row = bench(name, args.device, updates, args.pretrained, args.variant, Path(tmp))
            except RuntimeError as err:
                if not _is_oom(err):
                    raise
                row = {"setting": name, "device": args.device or "auto", "oom": True}
                if torch.cuda.is_available():
                    torch.cuda.empty_cache()
            rows.append(row)
            if row.get("oom"):
                print(f"{name:16s} OOM")
            else:
                peak = f", peak {row['peak_gib']:.2f} GiB" if row["peak_gib"] is not None else ""
                print(f"{name:16s} {row['device']:6s} batch {row['batch']:6s} "
                      f"{row['updates_per_sec']:8.3f} updates/s ({row['sec_per_update']:.3f} "
                      f"s/update over {row['updates']}){peak}")
    print("command: python " + shlex.join([sys.argv[0], *(argv if argv is not None
                                                            else sys.argv[1:])]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
