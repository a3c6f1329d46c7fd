"""The shard format of the atomic-action cache: every write and read of it is in this module.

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

The frame members of a shard are what :class:`drp_envs.atomic.TokenSpec` describes for one
frame, stored smaller (float16 flow, uint8 mask); a shard is checked against its cache's spec
when it is read. Shards are uncompressed, so the frame members can be memory-mapped.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from drp_envs.atomic import FRAME_KEYS, AtomicConfig
from drp_models.runtime.atomic_write import CorruptFileError, atomic_path, write_text

FORMAT_VERSION = 1
META_FILE = "meta.json"
SHARD_GLOB = "shard-*-of-*.npz"
SHARD_MEMBERS = (*FRAME_KEYS, "offsets", "lengths", "ids", "labels")
STORED_DTYPES: dict[str, type] = {  # dtype of each frame member in a shard
    "pixels": np.uint8,
    "atomic_flow": np.float16,
    "atomic_coords": np.float32,
    "atomic_mask": np.uint8,
}


def shard_name(shard: int, num_shards: int) -> str:
    """File name of shard ``shard`` of ``num_shards``: ``shard-00003-of-00008.npz``."""
    return f"shard-{shard:05d}-of-{num_shards:05d}.npz"


def report_name(shard: int, num_shards: int) -> str:
    """File name of the report beside shard ``shard`` of ``num_shards``."""
    return f"shard-{shard:05d}-of-{num_shards:05d}-report.json"


def cache_meta(config: AtomicConfig, min_frames: int, seed: int) -> dict:
    """What ``meta.json`` records of a cache: the extraction settings and the format."""
    return {
        "format_version": FORMAT_VERSION,
        "atomic_config": dataclasses.asdict(config),
        "image_size": config.image_size,
        "tokens_per_frame": config.tokens_per_frame,
        "min_frames": min_frames,
        "seed": seed,
    }


def write_json(path: Path, data: dict) -> None:
    """Write a cache file (``meta.json``, a shard report) atomically."""
    write_text(path, json.dumps(data, indent=1) + "\n")


REBUILD = "delete the cache folder and re-run `drp extract` on its videos"


def read_meta(cache_dir: str | Path, writing: bool = False) -> dict[str, Any]:
    """The ``meta.json`` of a cache folder, refused with a one-line error naming it when it is
    not JSON (`CorruptFileError`), not a cache's (a folder of something else) or of another
    cache format (``ValueError``). ``writing``: the advice suits ``drp extract --out``."""
    folder = Path(cache_dir)
    meta_path = folder / META_FILE
    advice = ("use another --out folder" if writing
              else "point it at a folder written by `drp extract`")
    try:
        text = meta_path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{folder} is not an atomic-action cache: no {META_FILE}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CorruptFileError(meta_path, str(err), REBUILD) from err
    try:
        meta = json.loads(text)
    except ValueError as err:
        raise CorruptFileError(meta_path, f"not JSON: {err}", REBUILD) from err
    if not isinstance(meta, dict) or not {"format_version", "atomic_config"} <= set(meta):
        raise ValueError(f"{meta_path} is not the {META_FILE} of an atomic-action cache (it lacks "
                         f"format_version / atomic_config): {folder} holds something else; "
                         f"{advice}")
    if meta["format_version"] != FORMAT_VERSION:
        raise ValueError(f"{folder} holds an atomic-action cache of format version "
                         f"{meta['format_version']!r}; this version of drp reads version "
                         f"{FORMAT_VERSION}: {'use another --out folder' if writing else REBUILD}")
    return meta


def _differences(old: Any, new: Any, prefix: str) -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new))
                for d in _differences(old.get(k), new.get(k), f"{prefix}.{k}")]
    return [] if old == new else [f"{prefix} {old!r} vs {new!r}"]


def check_meta(out_dir: Path, meta: dict) -> None:
    """Write ``meta.json``, or refuse a cache folder built with different settings (or holding a
    ``meta.json`` that is not a cache's)."""
    meta_path = out_dir / META_FILE
    if meta_path.exists():
        existing = read_meta(out_dir, writing=True)
        differ = [d for k in ("format_version", "atomic_config", "min_frames", "seed")
                  for d in _differences(existing.get(k), meta[k], k)]
        if differ:
            raise ValueError(
                f"{out_dir} holds a cache built with other settings (cache vs now: "
                f"{'; '.join(differ)}); use another --out folder or delete it"
            )
        return
    write_json(meta_path, meta)


def stored_tokens(tokens: dict[str, np.ndarray], config: AtomicConfig, num_frames: int
                  ) -> dict[str, np.ndarray]:
    """A video's tokens (``extract_clip`` of its ``num_frames`` frames) in their stored dtypes,
    checked against the cache's spec."""
    out = {key: np.asarray(tokens[key], STORED_DTYPES[key])
           for key in ("atomic_flow", "atomic_coords")}
    valid = np.asarray(tokens["atomic_mask"]) > 0.5
    out["atomic_mask"] = valid.astype(STORED_DTYPES["atomic_mask"])
    config.spec.check_arrays(out, lead=1, where="extract_clip")
    if len(out["atomic_flow"]) != num_frames:
        raise ValueError(f"extract_clip gave {len(out['atomic_flow'])} steps for "
                         f"{num_frames} frames")
    return out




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


def write_shard(path: Path, videos: list[dict], config: AtomicConfig) -> int:
    """Write the shard of ``videos`` (dicts of ``id``, ``label`` and the frame members)
    atomically: an uncompressed npz whose members can be memory-mapped. Returns its frames."""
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
            _write_member(zf, key, parts, (total, *frame_shape), STORED_DTYPES[key])
        for key, array in small.items():
            _write_member(zf, key, [array], array.shape, array.dtype)
    return total


def _mmap_npz_member(path: Path, archive: zipfile.ZipFile, name: str) -> np.ndarray | None:
    """Memory-map member ``name`` of an uncompressed npz, or ``None`` if it cannot be mapped."""
    info = archive.getinfo(name + ".npy")
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    with open(path, "rb") as handle:
        handle.seek(info.header_offset)
        local = handle.read(30)  # the zip local file header: name and extra lengths at 26, 28
        name_len = int.from_bytes(local[26:28], "little")
        extra_len = int.from_bytes(local[28:30], "little")
        handle.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(handle)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(handle)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(handle)
        else:
            return None
        if dtype.hasobject:
            return None
        offset = handle.tell()
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    order = "F" if fortran else "C"
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order=order)


def read_shard(path: Path, mmap: bool = True) -> dict[str, np.ndarray]:
    """Every member of a shard; with ``mmap`` the frame members are memory-mapped. A shard that
    cannot be read (cut short, damaged) is a `CorruptFileError` naming it and what to do."""
    try:
        return _read_shard(path, mmap)
    except CorruptFileError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError) as err:
        raise CorruptFileError(path, f"{type(err).__name__}: {err}", REBUILD_SHARD) from err


REBUILD_SHARD = "delete it and re-run `drp extract` on its videos to rebuild it"


def _read_shard(path: Path, mmap: bool) -> dict[str, np.ndarray]:
    with zipfile.ZipFile(path) as archive:
        names = {n.removesuffix(".npy") for n in archive.namelist()}
        missing = [m for m in SHARD_MEMBERS if m not in names]
        if missing:
            raise CorruptFileError(path, f"not an atomic-action shard: missing {missing}",
                                   REBUILD_SHARD)
        arrays: dict[str, np.ndarray] = {}
        if mmap:
            for key in FRAME_KEYS:
                mapped = _mmap_npz_member(path, archive, key)
                if mapped is not None:
                    arrays[key] = mapped
    with np.load(path, allow_pickle=False) as npz:
        for key in SHARD_MEMBERS:
            if key not in arrays:
                arrays[key] = npz[key]
    return arrays


def read_cache_config(cache_dir: str | Path) -> AtomicConfig:
    """The :class:`AtomicConfig` a cache folder was built with (from its ``meta.json``)."""
    meta_path = Path(cache_dir) / META_FILE
    stored = read_meta(cache_dir)["atomic_config"]
    if not isinstance(stored, dict):
        raise ValueError(f"{meta_path}: atomic_config is not a dict but {stored!r}; {REBUILD}")
    known = {f.name for f in dataclasses.fields(AtomicConfig)}
    try:
        return AtomicConfig(**{k: v for k, v in stored.items() if k in known})
    except ValueError as err:
        raise ValueError(f"{meta_path}: {err}; {REBUILD}") from err


def is_cache(path: Path) -> bool:
    """Whether ``path`` is a cache folder (it holds ``meta.json``)."""
    return path.is_dir() and (path / META_FILE).is_file()


def shard_contents(path: Path) -> tuple[list[str], int]:
    """(video ids, total frames) a shard holds, read from its small members only; a shard
    that lacks members raises ``KeyError``, one that cannot be read the reader's error."""
    with zipfile.ZipFile(path) as archive, np.load(path, allow_pickle=False) as npz:
        names = {n.removesuffix(".npy") for n in archive.namelist()}
        if not set(SHARD_MEMBERS) <= names:
            raise KeyError(f"{path} lacks members {sorted(set(SHARD_MEMBERS) - names)}")
        return [str(i) for i in npz["ids"]], int(npz["lengths"].sum())


def read_report(path: Path) -> dict[str, Any] | None:
    """The report beside a shard, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
