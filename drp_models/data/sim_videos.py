"""``drp videos``: the simulator pre-training corpus written as a corpus folder.

The videos come from :mod:`drp_envs.sim_corpus` (simulated bodies that are not the evaluation
targets); each is written as ``<source>-<n>.mp4``; ``labels.json`` maps every video id to its
source (the clip label, e.g. for t-SNE colouring), and ``corpus.json`` records the settings. The
folder is a corpus of the ``"files"`` layout (:mod:`drp_models.data.corpora`) that ``drp
extract`` reads as is. Every file is written atomically (``drp_models.runtime.atomic_write``): a
full disk or a folder that cannot be written is one ``FileWriteError`` line, and the temporaries
of a killed run are removed at the next start.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from drp_envs.image_size import check_image_size
from drp_envs.sim_corpus import (
    DEFAULT_SOURCES,
    Source,
    check_sources,
    render_videos,
    source_by_name,
)
from drp_models.data.video_io import write_video
from drp_models.runtime.atomic_write import (
    FileWriteError,
    ensure_folder,
    remove_stale_temps,
    write_text,
)


def _render_source(
    source: Source, out_dir: str, count: int, frames: int, seed: int, image_size: int
) -> list[tuple[str, str, int]]:
    """Render and write ``count`` videos of ``source``: [(video id, file name, frames)]."""
    written = []
    for video_id, video, fps in render_videos(source, count, frames, seed, image_size):
        # atomic, through a hidden temporary that corpus discovery skips
        final = write_video(Path(out_dir) / f"{video_id}.mp4", video, fps=fps)
        written.append((video_id, final.name, len(video)))
    return written


def render_corpus(
    out_dir: str | Path,
    videos_per_source: int = 4,
    frames: int = 50,
    seed: int = 0,
    image_size: int = 64,
    sources: Sequence[Source] = DEFAULT_SOURCES,
    progress: bool = True,
    workers: int = 1,
) -> list[Path]:
    """Render the simulator pre-training corpus into ``out_dir``.

    Args:
        out_dir: output folder (created); existing videos of the same names are replaced.
        videos_per_source: videos rendered from each source.
        frames: frames per video (25 or more to survive the default extraction filter).
        seed: fixes every episode, look and action sequence.
        image_size: side of the square frames.
        sources: which simulated tasks (default :data:`DEFAULT_SOURCES`).
        progress: tqdm bar over sources and a summary line.
        workers: processes rendering sources in parallel (1: in this process).

    Returns:
        the video files, in source order.
    """
    sources = tuple(sources)
    check_sources(sources)
    check_image_size(image_size)
    for name, value, low in (
        ("videos_per_source", videos_per_source, 1),
        ("frames", frames, 2),
        ("workers", workers, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    out = ensure_folder(out_dir)
    remove_stale_temps(out)  # videos and JSON files cut short by a killed run
    start = time.perf_counter()
    jobs = [(s, str(out), videos_per_source, frames, seed, image_size) for s in sources]
    bar = tqdm(total=len(sources), desc="render sources", unit="source", disable=not progress)
    results: list[list[tuple[str, str, int]]] = []
    if workers == 1:
        for job in jobs:
            results.append(_render_source(*job))
            bar.update()
    else:  # spawn: each worker opens its own GL context
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(_render_source, *job) for job in jobs]
            for future in futures:
                results.append(future.result())
                bar.update()
    bar.close()
    seconds = time.perf_counter() - start

    labels_path = out / "labels.json"
    labels = json.loads(labels_path.read_text()) if labels_path.is_file() else {}
    paths = []
    for source, written in zip(sources, results, strict=True):
        for video_id, file_name, _ in written:
            labels[video_id] = source.name
            paths.append(out / file_name)
    write_text(labels_path, json.dumps(dict(sorted(labels.items())), indent=1) + "\n")
    total_frames = sum(n for written in results for _, _, n in written)
    settings = {
        "sources": [asdict(s) for s in sources],
        "videos_per_source": videos_per_source,
        "frames": frames,
        "seed": seed,
        "image_size": image_size,
        "videos": len(paths),
        "total_frames": total_frames,
        "seconds": round(seconds, 2),
        "videos_per_second": round(len(paths) / seconds, 3),
    }
    write_text(out / "corpus.json", json.dumps(settings, indent=1) + "\n")
    if progress:
        print(
            f"rendered {len(paths)} videos ({total_frames} frames) from {len(sources)} sources "
            f"in {seconds:.1f} s: {len(paths) / seconds:.2f} videos/s, "
            f"{total_frames / seconds:.0f} frames/s -> {out}"
        )
    return paths


def _run(args: argparse.Namespace) -> int:
    """``drp videos``: 0 on success, 2 on bad input."""
    try:
        sources = DEFAULT_SOURCES
        if args.sources:
            sources = tuple(source_by_name(name) for name in args.sources.split(","))
        render_corpus(
            args.out,
            videos_per_source=args.per_source,
            frames=args.frames,
            seed=args.seed,
            image_size=args.image_size,
            sources=sources,
            progress=not args.quiet,
            workers=args.workers,
        )
    except (ValueError, FileWriteError) as err:
        print(f"drp videos: error: {err}", file=sys.stderr)
        return 2
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``drp videos`` on an ``argparse`` subparsers object."""
    parser = subparsers.add_parser(
        "videos",
        help="render the default pre-training video corpus from the simulators",
        description=(
            "Render <source>-<n>.mp4 videos of simulated bodies that are not evaluation "
            "targets (dm_control with randomized visuals and exploratory actions, Meta-World "
            "with noisy scripted policies) plus labels.json; `drp extract` reads the folder."
        ),
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--per-source", type=int, default=4, help="videos per source")
    parser.add_argument("--frames", type=int, default=50, help="frames per video")
    parser.add_argument("--seed", type=int, default=0, help="fixes every episode")
    parser.add_argument("--image-size", type=int, default=64, help="frame side")
    parser.add_argument("--workers", type=int, default=1, help="parallel render processes")
    parser.add_argument(
        "--sources",
        default="",
        help="comma-separated source names (default: all of "
        + ", ".join(s.name for s in DEFAULT_SOURCES)
        + ")",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_run)
    return parser
