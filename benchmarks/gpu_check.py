"""One prepared GPU check: CUDA-only tests, paper-preset pre-training and fine-tuning, one table.

On one CUDA GPU (about 8 minutes on an H100-class card):

1. the tests marked ``cuda`` (``pytest -m cuda``: skipped on machines without CUDA);
2. 50 pre-training steps of the paper preset, batch 16 x T=25, with bf16 AMP, for each stage
   (``benchmarks/pretrain_throughput.py`` workers);
3. 30 fine-tuning updates of the paper preset on DRP/WalkerRun-v0 (16 x 50) and DRP/Reach-v0
   (50 x 50) (``benchmarks/update_throughput.py`` workers);

each in a fresh process, and prints one table: seconds per update, peak GPU memory (allocated),
peak resident memory, status. ``--device cpu --quick`` runs the same script on CPU with the small
preset and a few steps (a test of the script itself, a few minutes).

Run::

    python benchmarks/gpu_check.py                      # on a GPU machine
    python benchmarks/gpu_check.py --device cpu --quick
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from side_by_side import ROOT, run_worker  # noqa: E402


def run_tests() -> dict:
    """``pytest -m cuda``: their outcome (all skipped without CUDA)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "cuda", "tests", "-p",
           "no:cacheprovider"]
    start = time.time()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                          env=dict(os.environ, MUJOCO_GL="egl"))
    tail = (proc.stdout.strip().splitlines() or ["(no output)"])[-1]
    return {"case": "pytest -m cuda", "status": "ok" if proc.returncode in (0, 5) else "FAILED",
            "detail": tail, "wall_s": time.time() - start}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--quick", action="store_true",
                        help="small preset, a few steps (checks the script itself)")
    parser.add_argument("--json", default=None, help="also write the table to this file")
    args = parser.parse_args(argv)
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu_check: --device cuda but this machine has no CUDA device", file=sys.stderr)
        return 2
    preset = "small" if args.quick else "paper"
    pre_steps, updates = (2, 2) if args.quick else (50, 30)
    start = time.time()
    threads = 1 if device == "cpu" else None  # CPU: one thread a process (README, Development)
    rows = [run_tests()]
    print(f"{rows[0]['case']}: {rows[0]['status']} ({rows[0]['detail']})", flush=True)
    pretrain = HERE / "pretrain_throughput.py"
    for stage in ("deconstruct", "recompose"):
        case = f"pretrain {preset} 16x25 {stage}"
        wargs = ["--preset", preset, "--batch-size", "16", "--stage", stage, "--seq-len", "25",
                 "--steps", str(pre_steps), "--warmup", "1", "--device", device]
        rows.append(_measure(case, pretrain, wargs, threads))
    update = HERE / "update_throughput.py"
    settings = ("small", "small-dmcr") if args.quick else ("paper-dmcr", "paper-metaworld")
    for setting in settings:
        wargs = ["--setting", setting, "--updates", str(updates), "--variant", "drp",
                 "--device", device]
        if args.quick:
            wargs += ["--set", "memory_check=false"]
        rows.append(_measure(f"finetune {setting}", update, wargs, threads))
    gpu = torch.cuda.get_device_name() if device.startswith("cuda") else "cpu"
    print(f"\n{gpu}, torch {torch.__version__}, total {time.time() - start:.0f} s")
    print(f"{'case':<34} {'status':<8} {'s/update':>9} {'peak GPU GiB':>13} {'peak RSS MiB':>13}")
    for r in rows:
        sec = f"{r['s_per_update']:9.3f}" if "s_per_update" in r else f"{'-':>9}"
        gpu_mem = f"{r['peak_cuda_gib']:13.2f}" if "peak_cuda_gib" in r else f"{'-':>13}"
        rss = f"{r['peak_rss_mib']:13.0f}" if "peak_rss_mib" in r else f"{'-':>13}"
        print(f"{r['case']:<34} {r['status']:<8} {sec} {gpu_mem} {rss}"
              + (f"  {r['detail']}" if r.get("detail") else ""))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    print("command: python " + shlex.join(["benchmarks/gpu_check.py",
                                           *(argv if argv is not None else sys.argv[1:])]))
    return 0 if all(r["status"] == "ok" for r in rows) else 1


def _measure(case: str, script: Path, wargs: list[str], threads: int | None) -> dict:
    try:
        r = run_worker(script, ROOT, wargs + (["--threads", str(threads)] if threads else []),
                       threads=threads)
    except RuntimeError as err:
        return {"case": case, "status": "FAILED", "detail": str(err).splitlines()[-1][:200]}
    if "oom" in r or "refused" in r:
        return {"case": case, "status": "OOM" if "oom" in r else "refused",
                "detail": (r.get("oom") or r.get("refused"))[:200]}
    row = {"case": case, "status": "ok", **r}
    print(f"{case}: {r['s_per_update']:.3f} s/update", flush=True)
    return row


if __name__ == "__main__":
    sys.exit(main())
