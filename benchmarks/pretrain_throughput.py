"""Pre-training throughput: training clips (T=25) per second, forward + backward + Adam step.

For each model preset and batch size, a `DRPModel` is trained on synthetic batches of the right
shapes (pixels uint8 [B, T, 64, 64, 3], atomic_flow [B, T, K, P, P, 2], ...) exactly as the loop
of `drp_models.pretrain` does it (`DRPModel.losses`, gradient clipping, Adam; bf16 autocast on
CUDA). The data pipeline is left out: `ClipSampler.sample` costs well under a millisecond.

Defaults: small at batch 16; paper at batch 16 and 4. The device is CUDA when present, else CPU.
A batch that does not fit in GPU memory is reported as OOM and the next one runs.

Run::

    python benchmarks/pretrain_throughput.py
    python benchmarks/pretrain_throughput.py --presets paper --batch-sizes 16 8 --steps 10
"""

from __future__ import annotations

import argparse
import contextlib
import shlex
import sys
import time

import torch

from drp_models.config import get_preset
from drp_models.device import autocast, default_device
from drp_models.model import DRPModel

DEFAULT_BATCHES = {"small": [16], "paper": [16, 4]}


def synthetic_batch(cfg, batch_size: int, seq_len: int, device: torch.device) -> dict:
    """Random clips with the shapes and dtypes `ClipSampler.sample` returns."""
    g = torch.Generator().manual_seed(0)
    k, p, s = cfg.dae.num_points, cfg.dae.patch_size, cfg.image.image_size
    mask = torch.ones(batch_size, seq_len, k)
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


def measure(preset: str, batch_size: int, seq_len: int, steps: int, warmup: int,
            device: torch.device, amp: bool) -> dict:
    """Clips/s of pre-training updates for one preset and batch size."""
    torch.manual_seed(0)
    cfg = get_preset(preset)
    model = DRPModel(cfg).to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4, eps=1e-5)
    masking = torch.Generator(device=device).manual_seed(0)
    batch = synthetic_batch(cfg, batch_size, seq_len, device)
    ctx = autocast(device) if amp else contextlib.nullcontext()

    def update() -> float:
        with ctx:
            loss, _ = model.losses(batch, generator=masking)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 100.0)
        optimizer.step()
        return float(loss.detach())

    for _ in range(warmup):
        update()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    for _ in range(steps):
        update()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = (time.perf_counter() - start) / steps
    result = {"preset": preset, "batch": batch_size, "s_per_update": seconds,
              "clips_per_s": batch_size / seconds,
              "params_M": sum(p.numel() for p in model.parameters()) / 1e6}
    if device.type == "cuda":
        result["peak_GiB"] = torch.cuda.max_memory_allocated(device) / 2**30
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["small", "paper"])
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=None,
                        help="batch sizes for every preset (default: small 16; paper 16 and 4)")
    parser.add_argument("--seq-len", type=int, default=25, help="clip length T (Table 5: 25)")
    parser.add_argument("--steps", type=int, default=3, help="timed updates per case")
    parser.add_argument("--warmup", type=int, default=1, help="untimed updates first")
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--no-amp", action="store_true", help="fp32 on CUDA (no bf16 autocast)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device) if args.device else default_device()
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    amp = device.type == "cuda" and not args.no_amp
    print(f"device: {name}  torch {torch.__version__}  threads {torch.get_num_threads()}  "
          f"amp(bf16): {amp}  T={args.seq_len}  steps={args.steps} (+{args.warmup} warm-up)")
    print(f"{'preset':<7} {'batch':>5} {'params(M)':>9} {'s/update':>9} {'clips/s':>9} "
          f"{'peak GiB':>8}")
    for preset in args.presets:
        for batch_size in args.batch_sizes or DEFAULT_BATCHES.get(preset, [16]):
            try:
                r = measure(preset, batch_size, args.seq_len, args.steps, args.warmup, device, amp)
            except torch.cuda.OutOfMemoryError:
                print(f"{preset:<7} {batch_size:>5} {'':>9} {'OOM':>9}")
                torch.cuda.empty_cache()
                continue
            peak = f"{r['peak_GiB']:8.2f}" if "peak_GiB" in r else f"{'-':>8}"
            print(f"{preset:<7} {batch_size:>5} {r['params_M']:9.2f} {r['s_per_update']:9.3f} "
                  f"{r['clips_per_s']:9.2f} {peak}", flush=True)
    print("reproduce: python benchmarks/pretrain_throughput.py "
          + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])))


if __name__ == "__main__":
    main()
