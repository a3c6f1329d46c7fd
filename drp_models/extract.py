"""The atomic-action cache of a video corpus (``drp extract``), built in resumable shards.

Each video is read, squashed to ``image_size`` and passed WHOLE through
:func:`drp_envs.atomic.extract_clip`, so keypoint tracking runs through the entire video
(forward and backward, each slot keeping its point until it is lost: ``clip_tracking`` of
:class:`~drp_envs.atomic.AtomicConfig`); the clip sampler later cuts windows out of these
per-video token streams.

Layout of a cache folder::

    meta.json                          atomic config, image size, format version
    shard-00000-of-00004.npz           one shard (uncompressed npz, see below)
    shard-00000-of-00004-report.json   ok ids, skipped ids with the reason, too-short ids

A shard holds, for all its videos concatenated along the frame axis:

==================  ===========================  ==========================================
member              dtype, shape                 meaning
==================  ===========================  ==========================================
``pixels``          uint8 [N, S, S, 3]           the frames
``atomic_flow``     float16 [N, K, P, P, 2]      flow patches (pixels), drp_envs.atomic.spec
``atomic_coords``   float32 [N, K, 2]            point positions in [0, 1]
``atomic_mask``     uint8 [N, K]                 1 where a token is valid
``offsets``         int64 [V]                    first frame of each video
``lengths``         int64 [V]                    frames of each video
``ids``             str [V]                      video ids
``labels``          str [V]                      labels ("" when unknown)
==================  ===========================  ==========================================

Records are split deterministically: sorted by id, record ``i`` goes to shard ``i % n``. A shard
is written to a temporary file and renamed into place, then its report; a killed run leaves only
a temporary file that the next run ignores and replaces. A video that cannot be read is skipped
and listed in the report, never a crash.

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
import dataclasses
import hashlib
import json
import sys
import time
import traceback
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drp_envs.atomic import AtomicActionExtractor, AtomicConfig, extract_clip
from drp_models.atomic_write import FileWriteError, atomic_path, remove_stale_temps, write_text
from drp_models.corpora import LAYOUTS, VideoRecord, discover, load_frames
from drp_models.video_io import VideoReadError

FORMAT_VERSION = 1
META_FILE = "meta.json"
SHARD_GLOB = "shard-*-of-*.npz"
SHARD_MEMBERS = (
    "pixels",
    "atomic_flow",
    "atomic_coords",
    "atomic_mask",
    "offsets",
    "lengths",
    "ids",
    "labels",
)


def shard_name(shard: int, num_shards: int) -> str:
    """File name of shard ``shard`` of ``num_shards``: ``shard-00003-of-00008.npz``."""
    return f"shard-{shard:05d}-of-{num_shards:05d}.npz"


def report_name(shard: int, num_shards: int) -> str:
    """File name of the report beside shard ``shard`` of ``num_shards``."""
    return f"shard-{shard:05d}-of-{num_shards:05d}-report.json"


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
        with zipfile.ZipFile(path) as archive, np.load(path, allow_pickle=False) as npz:
            names = {n.removesuffix(".npy") for n in archive.namelist()}
            if not set(SHARD_MEMBERS) <= names:
                return "it lacks members"
            ids, lengths = list(npz["ids"]), npz["lengths"]
    except (OSError, ValueError, zipfile.BadZipFile, KeyError, EOFError):
        return "it cannot be read"
    if ids != stored.get("ok") or int(lengths.sum()) != stored.get("num_frames"):
        return "it does not hold the videos its report lists"
    return None


def _meta(config: AtomicConfig, min_frames: int, seed: int) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "atomic_config": dataclasses.asdict(config),
        "image_size": config.image_size,
        "tokens_per_frame": config.tokens_per_frame,
        "min_frames": min_frames,
        "seed": seed,
    }


def _write_json(path: Path, data: dict) -> None:
    write_text(path, json.dumps(data, indent=1) + "\n")


def _check_meta(out_dir: Path, meta: dict) -> None:
    """Write ``meta.json``, or refuse a cache folder built with different settings."""
    meta_path = out_dir / META_FILE
    if meta_path.exists():
        existing = json.loads(meta_path.read_text())
        keys = ("format_version", "atomic_config", "min_frames", "seed")
        differ = [k for k in keys if existing.get(k) != meta[k]]
        if differ:
            raise ValueError(
                f"{out_dir} holds a cache built with other settings ({', '.join(differ)} "
                f"differ: {[existing.get(k) for k in differ]} vs {[meta[k] for k in differ]}); "
                "use another --out folder or delete it"
            )
        return
    _write_json(meta_path, meta)


def _tokens(
    frames: np.ndarray, extractor: AtomicActionExtractor, seed: int
) -> dict[str, np.ndarray]:
    tokens = extract_clip(frames, foreground=None, seed=seed, extractor=extractor)
    out = {
        "atomic_flow": np.asarray(tokens["atomic_flow"], dtype=np.float16),
        "atomic_coords": np.asarray(tokens["atomic_coords"], dtype=np.float32),
        "atomic_mask": (np.asarray(tokens["atomic_mask"]) > 0.5).astype(np.uint8),
    }
    extractor.config.spec.check_arrays(out, lead=1, where="extract_clip")
    if len(out["atomic_flow"]) != len(frames):
        raise ValueError(f"extract_clip gave {len(out['atomic_flow'])} steps for "
                         f"{len(frames)} frames")
    return out


FRAME_DTYPES = {
    "pixels": np.uint8,
    "atomic_flow": np.float16,
    "atomic_coords": np.float32,
    "atomic_mask": np.uint8,
}


def _write_member(archive: zipfile.ZipFile, name: str, parts: list[np.ndarray], shape, dtype):
    """Stream ``parts`` (concatenated on axis 0) into ``name.npy`` without joining them."""
    header = {
        "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
        "fortran_order": False,
        "shape": tuple(shape),
    }
    with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
        np.lib.format.write_array_header_1_0(member, header)
        for part in parts:
            member.write(np.ascontiguousarray(part, dtype=dtype).tobytes())


def _save_shard(path: Path, videos: list[dict], config: AtomicConfig) -> int:
    """Write the shard atomically: an uncompressed npz whose members can be memory-mapped."""
    frame_shapes = config.spec.shapes(pixels=True)
    lengths = np.array([len(v["pixels"]) for v in videos], dtype=np.int64)
    total = int(lengths.sum())
    small = {
        "lengths": lengths,
        "offsets": (np.cumsum(lengths) - lengths).astype(np.int64),
        "ids": np.array([v["id"] for v in videos], dtype=str),
        "labels": np.array([v["label"] or "" for v in videos], dtype=str),
    }

    with (
        atomic_path(path) as tmp,
        zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf,
    ):
        for key, frame_shape in frame_shapes.items():
            parts = [v[key] for v in videos]
            _write_member(zf, key, parts, (total, *frame_shape), FRAME_DTYPES[key])
        for key, array in small.items():
            _write_member(zf, key, [array], array.shape, array.dtype)
    return total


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
        data: a corpus folder (any layout of :mod:`drp_models.corpora`), a video file, or
            already discovered records.
        out_dir: the cache folder (created).
        shard, num_shards: which part of the sorted record list to build.
        config: atomic-action settings (default :class:`AtomicConfig`); frames are squashed to
            ``config.image_size``.
        min_frames: videos with fewer frames are dropped and reported (SSV2: 25).
        seed: base seed; each video's keypoint seed is :func:`video_seed` of it and the id.
        progress: show a tqdm bar and print a summary line.
        layout: force a corpus layout (see :data:`drp_models.corpora.LAYOUTS`).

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
    meta = _meta(config, min_frames, seed)
    path = out / shard_name(shard, num_shards)
    report = ExtractReport(shard_path=path, shard=shard, num_shards=num_shards)
    if isinstance(data, str | Path):
        records = discover(data, layout=layout)  # bad input fails before anything is written
    else:
        records = list(data)
    mine = split_records(records, shard, num_shards)
    report.inputs = {record.id: input_fingerprint(record) for record in mine}
    if path.exists() or report.report_path.exists():
        _check_meta(out, meta)
        stored = None
        if report.report_path.exists():
            try:
                stored = json.loads(report.report_path.read_text())
            except (OSError, ValueError):
                stored = None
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
    out.mkdir(parents=True, exist_ok=True)
    _check_meta(out, meta)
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
            tokens = _tokens(frames, extractor, video_seed(seed, record.id))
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
        report.num_frames = _save_shard(path, videos, config)
    else:  # every video failed: leave no shard that a later run would take as finished
        path.unlink(missing_ok=True)
    report.seconds = time.perf_counter() - start
    _write_json(report.report_path, report.to_json())
    if progress:
        print(report.summary())
    return report


def _run(args: argparse.Namespace) -> int:
    """``drp extract``: 0 on success, 1 if every video of the shard failed, 2 on bad input."""
    try:
        config = AtomicConfig(
            num_points=args.num_points,
            patch_size=args.patch_size,
            image_size=args.image_size,
            mode=args.mode,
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
    return 0 if report.ok or not report.skipped else 1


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
    parser.add_argument("--min-frames", type=int, default=25, help="drop shorter videos")
    parser.add_argument("--seed", type=int, default=0, help="base keypoint-sampling seed")
    parser.add_argument("--layout", choices=LAYOUTS, default=None, help="force a corpus layout")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_run)
    return parser
