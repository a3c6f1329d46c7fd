"""Finding the videos of a corpus on disk: three layouts, one list of :class:`VideoRecord`.

Layouts (auto-detected by :func:`discover`, or forced with ``layout=``):

``"files"``
    A folder, searched recursively, of video files (mp4/webm/avi/mkv/mov; hidden files and
    folders such as temporary files or ``.drp-cache`` are skipped). A video's id is its
    path relative to the folder without the extension. Labels, when a ``labels.json`` mapping
    ``{id: label}`` lies in the folder, come from it; ``drp videos`` maps each id to
    ``{"source", "policy", "frames"}``, and the source is the label.
``"ssv2"``
    The official Something-Something-V2 layout: ``<id>.webm`` files plus the labels JSON files
    (``something-something-v2-train.json`` style: a list of ``{"id", "label", "template",
    "placeholders"}``) in ``labels/`` or beside the videos (in the folder or its parent). A
    video's class is its ``template`` with the brackets removed ("Putting something on
    something"), else its ``label``; a video listed in no JSON file has no label.
``"frames"``
    Extracted frames ``<id>/000001.jpg, ...`` (as made for IPV/PreLAR) plus list files (``*.txt``
    in the folder or its parent) with lines ``id num_frames class``. Frame folders missing from
    every list file are kept without a label.

The minimum-length filter is not applied here: extraction applies it and reports it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drp_models.data.video_io import (
    FRAME_EXTENSIONS,
    VIDEO_EXTENSIONS,
    VideoReadError,
    read_frames_dir,
    read_video,
)

LAYOUTS = ("files", "ssv2", "frames")
SSV2_JSON_PATTERN = "something-something-v2-*.json"
_LIST_LINE = re.compile(r"^(\S+)\s+(\d+)(?:\s+(.*\S))?\s*$")


@dataclass(frozen=True)
class VideoRecord:
    """One video of a corpus.

    Attributes:
        id: unique id within the corpus.
        path: a video file, or the folder of its extracted frames.
        label: class label, ``None`` when unknown.
        num_frames: frame count when the layout states it (list files), else ``None``.
    """

    id: str
    path: Path
    label: str | None = None
    num_frames: int | None = None


def load_frames(record: VideoRecord, image_size: int = 64) -> np.ndarray:
    """All frames of ``record`` as uint8 ``[T, image_size, image_size, 3]`` RGB.

    Raises:
        VideoReadError: the video is missing or cannot be decoded.
    """
    path = Path(record.path)
    if path.is_dir():
        return read_frames_dir(path, image_size=image_size)
    return read_video(path, image_size=image_size)


def _hidden(path: Path, root: Path) -> bool:
    return any(part.startswith(".") for part in path.relative_to(root).parts)


def _video_files(root: Path) -> list[Path]:
    """Video files under ``root``, skipping hidden files and folders (temporary files, caches)."""
    return sorted(
        p
        for p in root.rglob("*")
        if p.suffix.lower() in VIDEO_EXTENSIONS and not _hidden(p, root) and p.is_file()
    )


def _is_frame_dir(path: Path) -> bool:
    return (
        not path.name.startswith(".")
        and path.is_dir()
        and any(p.suffix.lower() in FRAME_EXTENSIONS for p in path.iterdir() if p.is_file())
    )


def _ssv2_json_files(root: Path) -> list[Path]:
    places = [root, root / "labels", root.parent / "labels", root.parent]
    found: list[Path] = []
    for place in places:
        if place.is_dir():
            found.extend(sorted(place.glob(SSV2_JSON_PATTERN)))
    return list(dict.fromkeys(found))


def _ssv2_class(entry: dict) -> str | None:
    template = entry.get("template")
    if isinstance(template, str) and template:
        return " ".join(template.replace("[", "").replace("]", "").split())
    label = entry.get("label")
    return label if isinstance(label, str) and label else None


def _discover_ssv2(root: Path) -> list[VideoRecord]:
    labels: dict[str, str | None] = {}
    for file in _ssv2_json_files(root):
        try:
            entries = json.loads(file.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"SSV2 labels file {file} is not valid JSON: {err}") from err
        if not isinstance(entries, list):
            continue  # e.g. labels.json, a {template: index} mapping
        for entry in entries:
            if isinstance(entry, dict) and "id" in entry:
                labels.setdefault(str(entry["id"]), _ssv2_class(entry))
    return [
        VideoRecord(id=p.stem, path=p, label=labels.get(p.stem))
        for p in _video_files(root)
        if p.suffix.lower() == ".webm"
    ]


def _list_files(root: Path) -> list[Path]:
    found: list[Path] = []
    for place in (root, root.parent):
        found.extend(sorted(place.glob("*.txt")))
    return found


def _parse_list_file(file: Path) -> dict[str, tuple[int, str | None]] | None:
    """``{id: (num_frames, class)}``, or ``None`` when the file is not an ``id n class`` list."""
    entries: dict[str, tuple[int, str | None]] = {}
    for line in file.read_text(errors="replace").splitlines():
        if not line.strip():
            continue
        match = _LIST_LINE.match(line.strip())
        if match is None:
            return None
        video_id, count, label = match.groups()
        entries[video_id] = (int(count), label)
    return entries or None


def _discover_frames(root: Path) -> list[VideoRecord]:
    folders = {p.name: p for p in sorted(root.iterdir()) if _is_frame_dir(p)}
    listed: dict[str, tuple[int, str | None]] = {}
    for file in _list_files(root):
        entries = _parse_list_file(file)
        if entries is not None and any(video_id in folders for video_id in entries):
            for video_id, value in entries.items():
                listed.setdefault(video_id, value)
    records = []
    for video_id, folder in folders.items():
        count, label = listed.get(video_id, (None, None))
        records.append(VideoRecord(id=video_id, path=folder, label=label, num_frames=count))
    return records


def _discover_files(root: Path) -> list[VideoRecord]:
    labels: dict = {}
    labels_file = root / "labels.json"
    if labels_file.is_file():
        try:
            loaded = json.loads(labels_file.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"labels file {labels_file} is not valid JSON: {err}") from err
        if isinstance(loaded, dict):
            labels = loaded
    records = []
    for path in _video_files(root):
        video_id = path.relative_to(root).with_suffix("").as_posix()
        label = labels.get(video_id)
        if isinstance(label, dict):  # drp videos: {"source": ..., "policy": ..., "frames": ...}
            label = label.get("source")
        records.append(VideoRecord(video_id, path, None if label is None else str(label)))
    return records


def detect_layout(path: str | Path) -> str:
    """Which of :data:`LAYOUTS` the folder ``path`` holds.

    Raises:
        ValueError: ``path`` is not a folder or holds no videos in any layout.
    """
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"video corpus folder not found: {root}")
    videos = _video_files(root)
    if videos and any(p.suffix.lower() == ".webm" for p in videos) and _ssv2_json_files(root):
        return "ssv2"
    if videos:
        return "files"
    if any(_is_frame_dir(p) for p in root.iterdir()):
        return "frames"
    raise ValueError(
        f"no videos found in {root}: expected video files ({', '.join(VIDEO_EXTENSIONS)}), "
        f"the Something-Something-V2 layout (<id>.webm + {SSV2_JSON_PATTERN}), or frame "
        "folders <id>/000001.jpg with a list file of 'id num_frames class' lines"
    )


def discover(path: str | Path, layout: str | None = None) -> list[VideoRecord]:
    """All videos of the corpus at ``path``, sorted by id.

    Args:
        path: the corpus folder, or a single video file.
        layout: one of :data:`LAYOUTS` to skip auto-detection.

    Raises:
        ValueError: unknown layout, duplicate ids, or no videos found.
    """
    root = Path(path)
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if root.is_file():
        if root.suffix.lower() not in VIDEO_EXTENSIONS:
            raise ValueError(f"{root} is not a video file (expected {', '.join(VIDEO_EXTENSIONS)})")
        return [VideoRecord(id=root.stem, path=root)]
    if layout is None:
        layout = detect_layout(root)
    elif not root.is_dir():
        raise ValueError(f"video corpus folder not found: {root}")
    finders = {"files": _discover_files, "ssv2": _discover_ssv2, "frames": _discover_frames}
    records = sorted(finders[layout](root), key=lambda r: r.id)
    if not records:
        raise ValueError(f"no videos found in {root} with layout {layout!r}")
    duplicates = [a.id for a, b in zip(records, records[1:], strict=False) if a.id == b.id]
    if duplicates:
        raise ValueError(f"duplicate video ids in {root}: {duplicates[:5]}")
    return records


__all__ = [
    "LAYOUTS",
    "VideoReadError",
    "VideoRecord",
    "detect_layout",
    "discover",
    "load_frames",
]
