"""Timing two versions of the code side by side: a git ref checked out beside the working tree.

Speeds on a shared 2-core machine drift by up to ~1.5x over an hour, so a speed-up is only
meaningful when both versions run in the same session, alternating. :func:`checkout` puts a ref
into a temporary worktree; :func:`run_worker` runs a benchmark script in worker mode against a
source tree (that tree first on ``sys.path``) and returns the JSON line it prints;
:func:`alternate` runs old and new in turns and reports each round and the median ratio
(:func:`print_round`, :func:`summarize`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def checkout(ref: str) -> Iterator[Path]:
    """A temporary ``git worktree`` of ``ref`` (removed afterwards)."""
    tmp = Path(tempfile.mkdtemp(prefix="drp-baseline-"))
    tree = tmp / "tree"
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree),
                        ref], check=True, capture_output=True, text=True)
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"cannot check out {ref!r}: {err.stderr.strip()}") from err
    try:
        yield tree
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                       capture_output=True)
        with contextlib.suppress(OSError):
            tmp.rmdir()


def run_worker(script: Path, tree: Path, args: list[str], threads: int | None,
               timeout: float | None = None) -> dict:
    """Run ``script --worker-tree tree *args`` in a fresh interpreter; its last JSON line."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    cmd = [sys.executable, str(script), "--worker-tree", str(tree), *args]
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True,
                          timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed ({shlex.join(cmd)}):\n{proc.stderr[-3000:]}")
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"worker printed no result ({shlex.join(cmd)}):\n{proc.stdout[-2000:]}")
    return json.loads(lines[-1])


def alternate(rounds: int, measure_old: Callable[[], dict], measure_new: Callable[[], dict],
              key: str, label: str) -> dict:
    """Run old, new, old, new, ... ``rounds`` times; print each and the median of old / new.

    ``key`` names the figure (seconds per update: lower is better) in the workers' results."""
    olds, news = [], []
    for r in range(rounds):
        old, new = measure_old(), measure_new()
        olds.append(old[key])
        news.append(new[key])
        print_round(label, r, old[key], new[key])
    return summarize(label, olds, news)


def print_round(label: str, index: int, old: float, new: float) -> None:
    """One round's line: both figures (seconds) and their ratio."""
    print(f"  {label} round {index + 1}: baseline {old:.3f} s, this tree {new:.3f} s, "
          f"speed-up {old / new:.2f}x", flush=True)


def summarize(label: str, olds: list[float], news: list[float]) -> dict:
    """The medians of paired rounds (seconds, lower is better) and of their ratios, printed;
    the per-round figures kept (``baseline_rounds_s``, ``new_rounds_s``)."""
    ratios = [o / n for o, n in zip(olds, news, strict=True)]
    result = {"baseline_s": statistics.median(olds), "new_s": statistics.median(news),
              "median_speedup": statistics.median(ratios), "speedups": ratios,
              "baseline_rounds_s": olds, "new_rounds_s": news}
    print(f"  {label}: median baseline {result['baseline_s']:.3f} s, this tree "
          f"{result['new_s']:.3f} s, median speed-up {result['median_speedup']:.2f}x "
          f"over {len(ratios)} rounds", flush=True)
    return result


def use_tree(tree: str | Path) -> None:
    """Import the project from ``tree`` only: put it first on ``sys.path`` and drop the
    editable-install finder, which would otherwise serve modules ``tree`` lacks from the
    installed checkout (a newer tree's modules leaking into a baseline's measurement)."""
    sys.path.insert(0, str(Path(tree).resolve()))
    sys.meta_path[:] = [f for f in sys.meta_path
                        if "editable" not in getattr(f, "__module__", "")
                        and "editable" not in type(f).__name__.lower()]


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, MiB (Linux ``ru_maxrss`` is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
