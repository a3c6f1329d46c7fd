"""``drp videos``: the simulator pre-training corpus written as a corpus folder.

The videos come from :mod:`drp_envs.sim_corpus` (simulated bodies that are not the evaluation
targets); each is written as ``<source>-<n>.mp4``. Beside them:

* ``labels.json``: ``{video id: {"source", "policy", "frames"}}``; the source is the clip's
  label (:mod:`drp_models.data.corpora` reads it, e.g. for t-SNE colouring);
* ``corpus.json``: the settings, the sources, and the videos and frames per source and policy;
* ``split.json``: the held-out split (:mod:`drp_models.data.split`), by source and by episode.

The folder is a corpus of the ``"files"`` layout that ``drp extract`` reads as is.

Videos are rendered in worker processes, one video per job, with a progress bar over videos.
Every video is a fixed function of (seed, source, index, frames, image size), so a rerun into
the same folder skips the videos already there and ends with the same corpus as a run that was
never stopped: ``labels.json`` and ``corpus.json`` are checkpointed while rendering, and a rerun
with other settings (seed, frames, image size, or a source defined otherwise) is refused.
Every file is written atomically (``drp_models.runtime.atomic_write``): a full disk or a folder
that cannot be written is one ``FileWriteError`` line, and the temporaries of a killed run are
removed at the next start.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from drp_envs.image_size import check_image_size
from drp_envs.processes import exit_with_parent
from drp_envs.sim_corpus import (
    DEFAULT_SOURCES,
    METAWORLD_STRIDE,
    Recorder,
    Source,
    check_sources,
    policy_of,
    source_by_name,
    with_metaworld_stride,
)
from drp_models.data.split import HELD_OUT_BODIES, Clip, make_split, write_split
from drp_models.data.video_io import read_video, write_video
from drp_models.runtime.atomic_write import (
    FileWriteError,
    ensure_folder,
    remove_stale_temps,
    write_text,
)

CORPUS_FORMAT = 2  # corpus.json with render settings, per-clip labels.json, split.json
DEFAULT_VIDEOS_PER_SOURCE = 54  # divisible by 2 and 3: every policy gets the same share
DEFAULT_FRAMES = 60
CHECKPOINT_SECONDS = 30.0  # labels.json and corpus.json are rewritten this often while rendering
_SETTINGS = ("seed", "frames", "image_size")

_recorder: Recorder | None = None  # a process's recorder of the source it rendered last


def _render_video(source: Source, index: int, out_dir: str, frames: int, seed: int,
                  image_size: int) -> tuple[str, str, int]:
    """Render and write video ``index`` of ``source``: (video id, policy, frames).

    The process keeps the source's recorder for the next video (jobs come source by source).
    """
    global _recorder
    if _recorder is None or _recorder.source != source:
        _close_recorder()
        _recorder = Recorder(source, image_size)
    video_id, video, policy = _recorder.clip(index, frames, seed)
    # atomic, through a hidden temporary that corpus discovery skips
    write_video(Path(out_dir) / f"{video_id}.mp4", video, fps=_recorder.fps)
    return video_id, policy, len(video)


def _close_recorder() -> None:
    global _recorder
    if _recorder is not None:
        _recorder.close()
        _recorder = None


def _source_json(source: Source) -> dict:
    return json.loads(json.dumps(asdict(source)))


def _stored_corpus(out: Path, settings: dict, sources: Sequence[Source]) -> tuple[dict, dict]:
    """(corpus.json, labels.json) of an earlier run into ``out``, checked against this one's
    settings; two empty dicts for a folder no run has checkpointed."""
    path = out / "corpus.json"
    if not path.is_file():
        return {}, {}
    stored = json.loads(path.read_text())
    if stored.get("format") != CORPUS_FORMAT:
        raise ValueError(f"{out} holds a corpus written by an older `drp videos` (no render "
                         "settings recorded); use another --out folder or delete it")
    differ = [k for k in _SETTINGS if stored.get(k) != settings[k]]
    if differ:
        raise ValueError(
            f"{out} holds a corpus rendered with other settings ({', '.join(differ)}: "
            f"{[stored.get(k) for k in differ]} vs {[settings[k] for k in differ]}); "
            "use another --out folder or delete it"
        )
    known = {s["name"]: s for s in stored.get("sources", [])}
    for source in sources:
        if source.name in known and known[source.name] != _source_json(source):
            raise ValueError(f"{out} holds videos of {source.name} rendered otherwise "
                             f"({known[source.name]}); use another --out folder or delete it")
    labels_path = out / "labels.json"
    labels = json.loads(labels_path.read_text()) if labels_path.is_file() else {}
    return stored, {v: clip for v, clip in labels.items() if (out / f"{v}.mp4").is_file()}


def _corpus_json(settings: dict, sources: dict[str, dict], labels: dict, out: Path,
                 complete: bool, last_run: dict) -> dict:
    counts: dict[str, dict[str, dict[str, int]]] = {}
    policies: dict[str, dict[str, int]] = {}
    for clip in labels.values():
        for table in (counts.setdefault(clip["source"], {}), policies):
            entry = table.setdefault(clip["policy"], {"videos": 0, "frames": 0})
            entry["videos"] += 1
            entry["frames"] += clip["frames"]
    return {
        "format": CORPUS_FORMAT,
        "complete": complete,
        **settings,
        "sources": list(sources.values()),
        "videos": len(labels),
        "total_frames": sum(clip["frames"] for clip in labels.values()),
        "disk_bytes": sum((out / f"{v}.mp4").stat().st_size for v in labels
                          if (out / f"{v}.mp4").is_file()),
        "policies": dict(sorted(policies.items())),
        "counts": {name: dict(sorted(counts[name].items())) for name in sorted(counts)},
        "last_run": last_run,
    }


def _write_records(out: Path, settings: dict, sources: dict[str, dict], labels: dict,
                   complete: bool, last_run: dict) -> None:
    """labels.json, then corpus.json (a killed run leaves both describing what it finished)."""
    write_text(out / "labels.json", json.dumps(dict(sorted(labels.items())), indent=1) + "\n")
    record = _corpus_json(settings, sources, labels, out, complete, last_run)
    write_text(out / "corpus.json", json.dumps(record, indent=1) + "\n")


def render_corpus(
    out_dir: str | Path,
    videos_per_source: int = DEFAULT_VIDEOS_PER_SOURCE,
    frames: int = DEFAULT_FRAMES,
    seed: int = 0,
    image_size: int = 64,
    sources: Sequence[Source] = DEFAULT_SOURCES,
    progress: bool = True,
    workers: int = 1,
    allow_targets: bool = False,
    held_out_bodies: int = HELD_OUT_BODIES,
) -> list[Path]:
    """Render the simulator pre-training corpus into ``out_dir``.

    Args:
        out_dir: output folder (created). Videos already there from an earlier run with the same
            settings are kept, not rendered again; other settings are refused (ValueError).
        videos_per_source: videos rendered from each source; video n uses policy
            ``n % len(source.policies)`` (see :data:`drp_envs.sim_corpus.POLICIES`).
        frames: frames per video (25 or more to survive the default extraction filter).
        seed: fixes every episode, look, action sequence and the held-out split.
        image_size: side of the square frames.
        sources: which simulated tasks (default :data:`DEFAULT_SOURCES`).
        progress: tqdm bar over videos and a summary line.
        workers: processes rendering videos in parallel (1: in this process).
        allow_targets: render evaluation-target bodies too. Only for diagnostics such as the
            in-domain positive control of ``benchmarks/transfer.py``; a corpus made with it is
            never a DRP pre-training corpus.
        held_out_bodies: whole bodies per simulator that ``split.json`` holds out of training
            (:func:`drp_models.data.split.make_split`); 0 holds out episodes only.

    Returns:
        the video files of this call, in source order.
    """
    sources = tuple(sources)
    check_sources(sources, allow_targets=allow_targets)
    check_image_size(image_size)
    for name, value, low in (
        ("videos_per_source", videos_per_source, 1),
        ("frames", frames, 2),
        ("workers", workers, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    out = ensure_folder(out_dir)
    settings = {"seed": seed, "frames": frames, "image_size": image_size}
    stored, labels = _stored_corpus(out, settings, sources)
    remove_stale_temps(out)  # videos and JSON files cut short by a killed run
    described = {s["name"]: s for s in stored.get("sources", [])}
    described.update({s.name: _source_json(s) for s in sources})
    by_name = {s.name: s for s in sources}
    wanted = [(s, n) for s in sources for n in range(videos_per_source)]
    todo = []
    for source, n in wanted:
        video_id = f"{source.name}-{n}"
        path = out / f"{video_id}.mp4"
        if not stored or not path.is_file():  # no checkpoint yet: nothing can be trusted
            todo.append((source, n))
        elif video_id not in labels:  # finished after the last checkpoint of a killed run
            count = len(read_video(path, image_size=image_size))
            labels[video_id] = {"source": source.name, "policy": policy_of(source, n),
                                "frames": count}
    start = time.perf_counter()
    last_run = {"rendered": 0, "kept": len(wanted) - len(todo), "workers": workers}
    bar = tqdm(total=len(wanted), initial=len(wanted) - len(todo), desc="render videos",
               unit="video", disable=not progress)
    checkpoint = 0.0 if not stored else time.perf_counter()  # the first video checkpoints

    def finished(video_id: str, policy: str, count: int, source: Source) -> None:
        nonlocal checkpoint
        labels[video_id] = {"source": source.name, "policy": policy, "frames": count}
        last_run["rendered"] += 1
        bar.update()
        if time.perf_counter() - checkpoint >= CHECKPOINT_SECONDS:
            _write_records(out, settings, described, labels, False, last_run)
            checkpoint = time.perf_counter()

    jobs = [(s, n, str(out), frames, seed, image_size) for s, n in todo]
    try:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                finished(*_render_video(*job), job[0])
        else:  # spawn: each worker opens its own GL context
            pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                       initializer=exit_with_parent)  # none outlives a kill
            try:
                futures: list[Future] = [pool.submit(_render_video, *job) for job in jobs]
                for job, future in zip(jobs, futures, strict=True):
                    finished(*future.result(), job[0])
            finally:  # an error or Ctrl-C: drop the queued videos, finished ones stay
                pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()
        _close_recorder()
    seconds = time.perf_counter() - start
    rendered_frames = sum(labels[f"{s.name}-{n}"]["frames"] for s, n in todo)
    last_run.update(seconds=round(seconds, 2), frames=rendered_frames,
                    seconds_per_frame=round(seconds / rendered_frames, 5) if todo else None)
    _write_records(out, settings, described, labels, True, last_run)
    clips = {
        video_id: Clip(clip["source"], _body(clip["source"], by_name, described),
                       described[clip["source"]]["simulator"], clip["policy"])
        for video_id, clip in labels.items()
    }
    write_split(out, make_split(clips, seed=seed, held_out_bodies=held_out_bodies))
    if progress:
        total = sum(clip["frames"] for clip in labels.values())
        rate = f": {seconds / rendered_frames * 1000:.1f} ms/frame" if todo else ""
        print(
            f"rendered {len(todo)} videos ({rendered_frames} frames) in {seconds:.1f} s{rate}, "
            f"kept {len(wanted) - len(todo)}; the corpus holds {len(labels)} videos "
            f"({total} frames) -> {out}"
        )
    return [out / f"{s.name}-{n}.mp4" for s, n in wanted]


def _body(name: str, sources: dict[str, Source], described: dict[str, dict]) -> str:
    """The body of source ``name``, also for a source of an earlier run that is not in this
    call (rebuilt from its description in corpus.json)."""
    if name in sources:
        return sources[name].body
    stored = dict(described[name])
    stored["vary"] = tuple(stored["vary"]) if isinstance(stored["vary"], list) else stored["vary"]
    return Source(**stored).body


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
            sources=with_metaworld_stride(sources, args.metaworld_stride),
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
            "Render <source>-<n>.mp4 videos of every simulated body that is not an evaluation "
            "target (dm_control with randomized visuals and correlated random actions, "
            "Meta-World with noisy scripted policies and random actions) plus labels.json, "
            "corpus.json and split.json; `drp extract` reads the folder. A rerun into the same "
            "folder keeps the videos already rendered."
        ),
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--per-source", type=int, default=DEFAULT_VIDEOS_PER_SOURCE,
                        help="videos per source")
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames per video")
    parser.add_argument("--seed", type=int, default=0, help="fixes every episode and the split")
    parser.add_argument("--image-size", type=int, default=64, help="frame side")
    parser.add_argument("--metaworld-stride", type=int, default=METAWORLD_STRIDE,
                        help="agent steps per recorded Meta-World frame")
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
