"""Throughput of atomic-action extraction (`drp extract`): videos/s and frames/s.

Renders a small simulator corpus (``drp videos``) unless ``--data`` names one, then times
``extract_corpus`` over it into a fresh cache folder (reading, squashing, flow, tracking,
patches and writing the shard), and, separately, the sampler drawing batches from the cache.

    MUJOCO_GL=egl .venv/bin/python benchmarks/extract_throughput.py
    MUJOCO_GL=egl .venv/bin/python benchmarks/extract_throughput.py --data /path/to/ssv2 --limit 200
    MUJOCO_GL=egl .venv/bin/python benchmarks/extract_throughput.py --flow learned

With ``--flow learned`` each clip's forward and backward flows go to the network in batched
calls (:meth:`drp_envs.atomic.AtomicActionExtractor.estimate_flows`). The printed frames/s also
give the time of a 200,000-frame corpus.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from drp_envs.atomic import AtomicConfig  # noqa: E402
from drp_models.data.corpora import discover  # noqa: E402
from drp_models.data.extract import extract_corpus  # noqa: E402
from drp_models.data.sampler import ClipSampler  # noqa: E402
from drp_models.data.sim_videos import render_corpus  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="a corpus folder (default: render one)")
    parser.add_argument("--limit", type=int, default=None, help="extract only the first N videos")
    parser.add_argument("--per-source", type=int, default=2, help="rendered videos per source")
    parser.add_argument("--frames", type=int, default=50, help="frames per rendered video")
    parser.add_argument("--num-points", type=int, default=16)
    parser.add_argument("--patch-size", type=int, default=16)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--mode", choices=("local", "global"), default="local")
    parser.add_argument("--clip-tracking", choices=("bidirectional", "online"),
                        default=AtomicConfig().clip_tracking,
                        help="how points are tracked through each video (see AtomicConfig)")
    parser.add_argument("--flow", choices=("dis", "learned"), default=AtomicConfig().flow,
                        help="dense flow estimator (AtomicConfig.flow)")
    parser.add_argument("--batch-size", type=int, default=16, help="sampler batch size")
    parser.add_argument("--keep", action="store_true", help="keep the rendered videos and cache")
    args = parser.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="drp-extract-bench-"))
    if args.data is None:
        data = work / "videos"
        start = time.perf_counter()
        paths = render_corpus(
            data, videos_per_source=args.per_source, frames=args.frames, progress=False
        )
        seconds = time.perf_counter() - start
        print(
            f"render (drp videos): {len(paths)} videos x {args.frames} frames in {seconds:.1f} s "
            f"= {len(paths) / seconds:.2f} videos/s, {len(paths) * args.frames / seconds:.0f} "
            "frames/s"
        )
    else:
        data = Path(args.data)
    records = discover(data)
    if args.limit is not None:
        records = records[: args.limit]
    config = AtomicConfig(
        num_points=args.num_points,
        patch_size=args.patch_size,
        image_size=args.image_size,
        mode=args.mode,
        clip_tracking=args.clip_tracking,
        flow=args.flow,
    )
    start = time.perf_counter()
    report = extract_corpus(records, work / "cache", config=config, min_frames=2, progress=False)
    seconds = time.perf_counter() - start
    print(
        f"extract (drp extract): {len(report.ok)} videos, {report.num_frames} frames in "
        f"{seconds:.2f} s = {len(report.ok) / seconds:.2f} videos/s, "
        f"{report.num_frames / seconds:.0f} frames/s "
        f"({len(report.skipped)} unreadable, config K={config.num_points} P={config.patch_size} "
        f"S={config.image_size} {config.mode}, {config.clip_tracking} tracking, "
        f"{config.flow} flow; 200,000 frames would take "
        f"{200_000 / max(report.num_frames / seconds, 1e-9) / 60:.0f} min)"
    )
    seq_len = min(25, max(_lengths(work / "cache")))
    sampler = ClipSampler(work / "cache", seq_len=seq_len)
    sampler.sample(args.batch_size)
    start, batches = time.perf_counter(), 50
    for _ in range(batches):
        sampler.sample(args.batch_size)
    seconds = time.perf_counter() - start
    print(
        f"sample (ClipSampler): {batches / seconds:.1f} batches/s of {args.batch_size} x "
        f"{seq_len} frames"
    )
    print("reproduce: MUJOCO_GL=egl .venv/bin/python " + shlex.join(sys.argv))
    if args.keep:
        print(f"videos and cache kept in {work}")
    else:
        shutil.rmtree(work)
    return 0


def _lengths(cache: Path) -> list[int]:
    import numpy as np

    lengths: list[int] = []
    for shard in sorted(cache.glob("shard-*.npz")):
        with np.load(shard) as npz:
            lengths.extend(int(n) for n in npz["lengths"])
    return lengths or [1]


if __name__ == "__main__":
    sys.exit(main())
