"""The atomic-action cache of a video corpus (``drp extract``), built in resumable shards.

Each video is read, squashed to ``image_size`` and passed WHOLE through
:func:`drp_envs.atomic.extract_clip`, so keypoint tracking runs through the entire video
(forward and backward, each slot keeping its point until it is lost: ``clip_tracking`` of
:class:`~drp_envs.atomic.AtomicConfig`); the clip sampler later cuts windows out of these
per-video token streams.

The cache folder and its shards are the format of :mod:`drp_models.data.shards`.

Records are split deterministically: sorted by id, record ``i`` goes to shard ``i % n``. A shard
is written to a temporary file and renamed into place, then its report; a killed run leaves only
a temporary file that the next run ignores and replaces. A video that cannot be read is skipped
and listed in the report, never a crash; when the shard holds the others, an
`UnreadableVideosWarning` names it too (whatever ``progress`` says).

A shard counts as finished, and is left as is by later runs, only when its report lists the
same inputs (each video's path, size and modification time) as the corpus holds now and the
shard holds exactly the videos and frames its report names. Otherwise it is rebuilt: a video
fixed or replaced after a failed run is extracted again. When every video of a shard fails, no
shard file is written (the report says why), so the next run tries again.

Memory and size: a shard is built in memory, then streamed to disk without being joined. At the
defaults (K = P = 16, 64 x 64) a frame costs about 28.8 KB (12 KB pixels, 16 KB float16 flow):
SSV2's 162K videos of ~45 frames are ~210 GB, so choose ``num_shards`` to keep a shard at a
size that fits in memory (e.g. 200 shards of ~1 GB). Readers memory-map the members.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
import traceback
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from drp_envs.atomic import AtomicActionExtractor, AtomicConfig, extract_clip
from drp_envs.output_paths import folder_problem
from drp_models.data.contact_sheet import write_contact_sheet
from drp_models.data.corpora import LAYOUTS, VideoRecord, discover, load_frames
from drp_models.data.shards import (
    cache_meta,
    check_meta,
    read_report,
    report_name,
    shard_contents,
    shard_name,
    stored_tokens,
    write_json,
    write_shard,
)
from drp_models.data.split import carry_split
from drp_models.data.video_io import VideoReadError
from drp_models.runtime.atomic_write import FileWriteError, ensure_folder, remove_stale_temps


def video_seed(seed: int, video_id: str) -> int:
    """The keypoint-sampling seed of one video, a fixed function of ``(seed, video_id)``."""
    digest = hashlib.sha256(f"{seed}:{video_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def split_records(records: Sequence[VideoRecord], shard: int, num_shards: int) -> list[VideoRecord]:
    """The records of shard ``shard``: sorted by id, record ``i`` goes to shard ``i % n``."""
    _check_shard(shard, num_shards)
    ordered = sorted(records, key=lambda r: r.id)
    return ordered[shard::num_shards]


def _check_shard(shard: int, num_shards: int) -> None:
    if not isinstance(num_shards, int) or num_shards < 1:
        raise ValueError(f"num_shards must be an int >= 1, got {num_shards!r}")
    if not isinstance(shard, int) or not 0 <= shard < num_shards:
        raise ValueError(f"shard must be an int in [0, {num_shards}), got {shard!r}")


@dataclass
class ExtractReport:
    """What one ``extract_corpus`` call did for its shard.

    Attributes:
        shard_path: the shard file.
        shard, num_shards: which shard.
        ok: ids extracted into the shard.
        skipped: ``{id: reason}`` for videos that could not be read or processed.
        too_short: ``{id: num_frames}`` for videos shorter than ``min_frames``.
        num_frames: frames stored in the shard.
        seconds: time spent building (0 when the shard already existed).
        rebuilt: False when the shard was already finished and left untouched.
        inputs: ``{id: fingerprint}`` of every record of the shard (see
            :func:`input_fingerprint`), as seen when the shard was built.
        written: whether a shard file holds the result (False when every video failed).
    """

    shard_path: Path
    shard: int
    num_shards: int
    ok: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    too_short: dict[str, int] = field(default_factory=dict)
    num_frames: int = 0
    seconds: float = 0.0
    rebuilt: bool = True
    inputs: dict[str, list[int]] = field(default_factory=dict)
    written: bool = True

    @property
    def report_path(self) -> Path:
        """The JSON report beside the shard."""
        return self.shard_path.with_name(report_name(self.shard, self.num_shards))

    def to_json(self) -> dict:
        """The report as written to ``report_path``."""
        return {
            "shard": self.shard,
            "num_shards": self.num_shards,
            "num_ok": len(self.ok),
            "num_skipped": len(self.skipped),
            "num_too_short": len(self.too_short),
            "num_frames": self.num_frames,
            "seconds": round(self.seconds, 3),
            "ok": self.ok,
            "skipped": self.skipped,
            "too_short": self.too_short,
            "written": self.written,
            "inputs": self.inputs,
        }

    def summary(self) -> str:
        """One line for the console."""
        if not self.rebuilt:
            return f"{self.shard_path.name}: already built, left as is"
        if not self.written:
            return (
                f"{self.shard_path.name}: not written: all {len(self.skipped)} videos failed "
                f"(see {self.report_path.name}); the next run tries them again"
            )
        rate = len(self.ok) / self.seconds if self.seconds > 0 else float("nan")
        return (
            f"{self.shard_path.name}: {len(self.ok)} videos ({self.num_frames} frames) in "
            f"{self.seconds:.1f} s ({rate:.2f} videos/s); {len(self.too_short)} too short, "
            f"{len(self.skipped)} unreadable (see {self.report_path.name})"
        )


def input_fingerprint(record: VideoRecord) -> list[int]:
    """``[size, mtime_ns]`` of a video file; of a frame folder, ``[total size, latest mtime_ns,
    number of files]``; ``[-1, -1]`` when it does not exist. Changes when the input does."""
    path = Path(record.path)
    try:
        if path.is_dir():
            stats = [p.stat() for p in sorted(path.iterdir()) if p.is_file()]
            return [
                sum(st.st_size for st in stats),
                max((st.st_mtime_ns for st in stats), default=0),
                len(stats),
            ]
        st = path.stat()
    except OSError:
        return [-1, -1]
    return [st.st_size, st.st_mtime_ns]


def _finished(path: Path, stored: dict, inputs: dict[str, list[int]]) -> str | None:
    """None when the shard at ``path`` is finished for these ``inputs``, else why it is not."""
    if stored.get("inputs") != inputs:
        return "its inputs changed since it was built (or its report predates input checks)"
    if not stored.get("written", True):
        return "the last run wrote no shard"
    try:
        ids, num_frames = shard_contents(path)
    except KeyError:
        return "it lacks members"
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        return "it cannot be read"
    if ids != stored.get("ok") or num_frames != stored.get("num_frames"):
        return "it does not hold the videos its report lists"
    return None


def extract_corpus(
    data: str | Path | Sequence[VideoRecord],
    out_dir: str | Path,
    shard: int = 0,
    num_shards: int = 1,
    config: AtomicConfig | None = None,
    min_frames: int = 25,
    seed: int = 0,
    progress: bool = True,
    layout: str | None = None,
) -> ExtractReport:
    """Build shard ``shard`` of ``num_shards`` of the atomic-action cache of a corpus.

    Args:
        data: a corpus folder (any layout of :mod:`drp_models.data.corpora`), a video file, or
            already discovered records.
        out_dir: the cache folder (created).
        shard, num_shards: which part of the sorted record list to build.
        config: atomic-action settings (default :class:`AtomicConfig`); frames are squashed to
            ``config.image_size``.
        min_frames: videos with fewer frames are dropped and reported (SSV2: 25).
        seed: base seed; each video's keypoint seed is :func:`video_seed` of it and the id.
        progress: show a tqdm bar and print a summary line.
        layout: force a corpus layout (see :data:`drp_models.data.corpora.LAYOUTS`).

    Returns:
        the :class:`ExtractReport` of the shard (also written as JSON beside it). When the
        shard is already finished (same inputs, complete) it is not rebuilt and the stored
        report is returned.
    """
    config = AtomicConfig() if config is None else config
    _check_shard(shard, num_shards)
    if not isinstance(min_frames, int) or min_frames < 1:
        raise ValueError(f"min_frames must be an int >= 1, got {min_frames!r}")
    out = Path(out_dir)
    meta = cache_meta(config, min_frames, seed)
    path = out / shard_name(shard, num_shards)
    report = ExtractReport(shard_path=path, shard=shard, num_shards=num_shards)
    if isinstance(data, str | Path):
        records = discover(data, layout=layout)  # bad input fails before anything is written
    else:
        records = list(data)
    mine = split_records(records, shard, num_shards)
    report.inputs = {record.id: input_fingerprint(record) for record in mine}
    if path.exists() or report.report_path.exists():
        check_meta(out, meta)
        stored = read_report(report.report_path)
        why = "it has no readable report" if stored is None else None
        why = why or (_finished(path, stored, report.inputs) if path.exists() else "no shard")
        if why is None:
            report.rebuilt = False
            report.ok, report.skipped = stored["ok"], stored["skipped"]
            report.too_short, report.num_frames = stored["too_short"], stored["num_frames"]
            if progress:
                print(report.summary())
            return report
        if progress and path.exists():
            print(f"{path.name}: rebuilding: {why}")
    ensure_folder(out)  # a file, or a path under one: a one-line error before any work
    check_meta(out, meta)
    remove_stale_temps(out)  # temporaries of killed runs (their process is gone)
    start = time.perf_counter()
    videos: list[dict] = []
    extractor = AtomicActionExtractor(config)  # one for all videos: reset() restarts it
    bar = tqdm(mine, desc=f"extract {path.stem}", unit="video", disable=not progress)
    for record in bar:
        try:
            frames = load_frames(record, image_size=config.image_size)
        except VideoReadError as err:
            report.skipped[record.id] = str(err)
            continue
        if len(frames) < min_frames:
            report.too_short[record.id] = len(frames)
            continue
        try:
            clip = extract_clip(frames, seed=video_seed(seed, record.id), extractor=extractor)
            tokens = stored_tokens(clip, config, len(frames))
        except Exception as err:  # one bad video must not lose the rest of the shard
            where = traceback.extract_tb(err.__traceback__)[-1]
            report.skipped[record.id] = (
                f"extraction failed: {type(err).__name__}: {err} "
                f"({Path(where.filename).name}:{where.lineno})"
            )
            continue
        videos.append({"id": record.id, "label": record.label, "pixels": frames, **tokens})
        report.ok.append(record.id)
    bar.close()
    report.written = bool(videos) or not report.skipped
    if report.written:
        report.num_frames = write_shard(path, videos, config)
    else:  # every video failed: leave no shard that a later run would take as finished
        path.unlink(missing_ok=True)
    report.seconds = time.perf_counter() - start
    write_json(report.report_path, report.to_json())
    carry_split(data, out)  # the corpus's split.json and a contact sheet, beside meta.json
    write_contact_sheet(out)
    if progress:
        print(report.summary())
    if report.skipped and report.written:  # said whatever `progress` says (drp extract --quiet)
        warnings.warn(f"{report.shard_path.name}: {len(report.skipped)} of {len(mine)} videos "
                      f"could not be read and were skipped ({_first_failure(report)}); see "
                      f"{report.report_path}", UnreadableVideosWarning, stacklevel=2)
    return report


class UnreadableVideosWarning(UserWarning):
    """Some videos of a shard could not be read; the shard holds the others."""


def _first_failure(report: ExtractReport) -> str:
    video_id, reason = next(iter(report.skipped.items()))
    return f"first {video_id}: {' '.join(str(reason).split())}"  # on one line


def _run(args: argparse.Namespace) -> int:
    """``drp extract``: 0 on success, 1 if every video of the shard failed, 2 on bad input; an
    error or a warning is one line on stderr whatever ``--quiet`` says (it silences progress)."""
    try:
        problem = folder_problem(args.out)
        if problem is not None:
            raise ValueError(f"--out {problem}")
        config = AtomicConfig(
            num_points=args.num_points,
            patch_size=args.patch_size,
            image_size=args.image_size,
            mode=args.mode,
            flow=args.flow,
        )
        report = extract_corpus(
            args.data,
            args.out,
            shard=args.shard,
            num_shards=args.num_shards,
            config=config,
            min_frames=args.min_frames,
            seed=args.seed,
            progress=not args.quiet,
            layout=args.layout,
        )
    except (ValueError, FileWriteError) as err:
        print(f"drp extract: error: {err}", file=sys.stderr)
        return 2
    if report.ok or not report.skipped:
        return 0
    print(f"drp extract: error: {report.shard_path.name}: none of its {len(report.skipped)} "
          f"videos could be read ({_first_failure(report)}); see {report.report_path}",
          file=sys.stderr)
    return 1


def add_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``drp extract`` on an ``argparse`` subparsers object."""
    defaults = AtomicConfig()
    parser = subparsers.add_parser(
        "extract",
        help="build the atomic-action cache of a video corpus (one shard per call)",
        description=(
            "Read a video corpus (video files, the Something-Something-V2 layout, or frame "
            "folders + list file), extract atomic actions over each whole video and write "
            "shard-i-of-n.npz to --out. A finished shard is never rebuilt; run shards in "
            "parallel with --shard i --num-shards n."
        ),
    )
    parser.add_argument("--data", required=True, help="corpus folder or video file")
    parser.add_argument("--out", required=True, help="cache folder")
    parser.add_argument("--shard", type=int, default=0, help="which shard (0-based)")
    parser.add_argument("--num-shards", type=int, default=1, help="number of shards")
    parser.add_argument("--num-points", type=int, default=defaults.num_points, help="K")
    parser.add_argument("--patch-size", type=int, default=defaults.patch_size, help="P")
    parser.add_argument("--image-size", type=int, default=defaults.image_size, help="frame side")
    parser.add_argument("--mode", choices=("local", "global"), default=defaults.mode)
    parser.add_argument("--flow", choices=("dis", "learned"), default=defaults.flow,
                        help="dense flow estimator (AtomicConfig.flow; docs/atomic.md)")
    parser.add_argument("--min-frames", type=int, default=25, help="drop shorter videos")
    parser.add_argument("--seed", type=int, default=0, help="base keypoint-sampling seed")
    parser.add_argument("--layout", choices=LAYOUTS, default=None, help="force a corpus layout")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_run)
    return parser
