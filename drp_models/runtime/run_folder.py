"""Run folders: one directory per run holding its config, metrics and TensorBoard events.

A run folder looks like::

    <logdir>/
        config.json          the run's configuration (written at start)
        metrics.jsonl        one JSON object per `RunLogger.log` call: {"step", "time", ...metrics}
        events.out.tfevents.*  the same scalars for TensorBoard (`tensorboard --logdir <logdir>`)
        videos/              clips written by `RunLogger.log_video` (mp4)
        checkpoints/         written by `drp_models.runtime.checkpoint` (not by this module)

Used by pre-training (`drp_models.pretrain`) and fine-tuning (`agents`). Under DDP only rank 0
writes; on other ranks every method is a no-op, so callers need no `if rank == 0` of their own.

Resuming: a run killed after its last checkpoint may have logged steps past it. Pass
``resume_step`` (the step of the checkpoint it resumes from) and the entries logged after that step
are dropped, from metrics.jsonl and from TensorBoard (``purge_step``), so the resumed run never logs
a step twice.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drp_models.runtime.atomic_write import as_write_error, atomic_path, ensure_folder, write_text

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
VIDEO_DIR = "videos"


def process_rank() -> int:
    """This process's rank under torch.distributed (or torchrun's RANK variable), else 0."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return int(os.environ.get("RANK", "0"))


def read_metrics(logdir: str | Path) -> list[dict[str, Any]]:
    """All entries of a run's metrics.jsonl, in order (a torn last line from a kill is skipped)."""
    path = Path(logdir) / METRICS_FILE
    if not path.exists():
        return []
    entries = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut short when the process was killed mid-write
    return entries


def _to_float(name: str, value: Any) -> float:
    """A metric value as a Python float (tensors and numpy scalars included)."""
    if hasattr(value, "item"):
        value = value.item()
    try:
        return float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"metric {name!r} must be a number, got {type(value).__name__}") from err


class RunLogger:
    """Writes a run folder: config.json, metrics.jsonl and TensorBoard scalars.

    Args:
        logdir: the run folder (created if missing).
        config: JSON-serialisable run configuration for ``config.json`` (left as is when None).
        resume_step: when resuming from a checkpoint at this step, drop entries logged after it.
        rank: the process rank; only rank 0 writes. Default: taken from torch.distributed / RANK.
        tensorboard: also write TensorBoard event files (default True).
    """

    def __init__(
        self,
        logdir: str | Path,
        config: Mapping[str, Any] | None = None,
        resume_step: int | None = None,
        rank: int | None = None,
        tensorboard: bool = True,
    ) -> None:
        self.logdir = Path(logdir)
        self.rank = process_rank() if rank is None else rank
        self.is_writer = self.rank == 0
        self._writer = None
        self._file = None
        if not self.is_writer:
            return
        ensure_folder(self.logdir)
        if config is not None:
            self.write_config(config)
        if resume_step is not None:
            self._truncate_after(resume_step)
        try:
            self._file = open(self.logdir / METRICS_FILE, "a", encoding="utf-8")
        except OSError as err:
            raise as_write_error(err, self.logdir / METRICS_FILE) from err
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self._writer = SummaryWriter(log_dir=str(self.logdir), purge_step=purge)

    def write_config(self, config: Mapping[str, Any]) -> Path:
        """Write ``config.json`` atomically (rank 0 only) and return its path."""
        path = self.logdir / CONFIG_FILE
        if not self.is_writer:
            return path
        return write_text(path, json.dumps(dict(config), indent=2, sort_keys=True, default=str)
                          + "\n")

    def _truncate_after(self, step: int) -> None:
        """Rewrite metrics.jsonl keeping only entries with ``step <= step``."""
        path = self.logdir / METRICS_FILE
        if not path.exists():
            return
        kept = [e for e in read_metrics(self.logdir) if int(e.get("step", 0)) <= step]
        write_text(path, "".join(json.dumps(e) + "\n" for e in kept))

    def log(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Append one entry {"step", "time", **metrics} and write each metric to TensorBoard."""
        if not self.is_writer:
            return
        if self._file is None:
            raise ValueError("RunLogger is closed")
        values = {name: _to_float(name, value) for name, value in metrics.items()}
        entry: dict[str, Any] = {"step": int(step), "time": time.time()}
        # JSON has no NaN/inf: they are written as null so every line stays valid JSON.
        entry.update({k: (v if math.isfinite(v) else None) for k, v in values.items()})
        self._file.write(json.dumps(entry) + "\n")
        self._file.flush()
        if self._writer is not None:
            for name, value in values.items():
                self._writer.add_scalar(name, value, global_step=int(step))

    def log_video(self, step: int, name: str, frames: Any, fps: int = 20) -> Path | None:
        """Write a clip (uint8 [T, H, W, 3]) to ``videos/<name>-<step>.mp4``; a strip of up to 8
        frames also goes to TensorBoard as an image. Returns the mp4 path (None off rank 0)."""
        if not self.is_writer:
            return None
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(
                f"log_video expects uint8 frames [T, H, W, 3], got {frames.dtype} {frames.shape}"
            )
        import cv2

        from drp_models.data.video_io import open_video_writer

        out = self.logdir / VIDEO_DIR / f"{name.replace('/', '_')}-{int(step):09d}.mp4"
        height, width = frames.shape[1:3]
        with atomic_path(out) as tmp:
            writer = open_video_writer(tmp, "mp4v", fps, (width, height), out.name)
            for frame in frames:
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            writer.release()
        if self._writer is not None:
            pick = np.linspace(0, len(frames) - 1, num=min(8, len(frames))).round().astype(int)
            strip = np.concatenate(list(frames[pick]), axis=1)  # [H, n*W, 3]
            self._writer.add_image(name, strip, global_step=int(step), dataformats="HWC")
        return out

    def close(self) -> None:
        """Flush and close the files (safe to call twice)."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
