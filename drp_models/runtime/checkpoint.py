"""Training checkpoints: atomic save, verified load, fallback to the newest good one, RNG states.

A checkpoint is a dict the training loop fills (model and optimizer state dicts, the step counter,
the data sampler's state, ...) plus, by convention, ``"rng": capture_rng_state()`` so that a run
killed and resumed continues the same random streams. Files live in ``<run>/checkpoints/`` as
``step-<step>.pt``, written through `drp_models.runtime.atomic_write` so that a kill during a
save never leaves a torn checkpoint behind.

Loading verifies the file (the CRC of every record of torch's zip format, then the unpickling):
a truncated, empty or overwritten file raises `CorruptFileError`. `load_newest_good` walks a run's
checkpoints from the newest down, sets a bad one aside (renamed ``<name>.corrupt``, never deleted)
with a warning that names it, and returns the newest one that loads.

Checkpoints are pickles (torch.save): load only files you trust, i.e. your own runs. Weights meant
for sharing go through `drp_models.pretrained` (safetensors) instead.
"""

from __future__ import annotations

import random
import re
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from drp_models.runtime.atomic_write import CorruptFileError, atomic_write

CHECKPOINT_DIR = "checkpoints"
CORRUPT_SUFFIX = ".corrupt"
_NAME = re.compile(r"^step-(\d+)\.pt$")
_ZIP_MAGIC = b"PK\x03\x04"
T = TypeVar("T")


class CheckpointFallbackWarning(UserWarning):
    """A bad checkpoint (or a file beside it) was skipped for an older one."""


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    """Where the checkpoint of ``step`` lives in a run folder."""
    return Path(run_dir) / CHECKPOINT_DIR / f"step-{int(step):09d}.pt"


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file in the same folder + os.replace)."""
    if not isinstance(state, dict):
        raise ValueError(f"checkpoint state must be a dict, got {type(state).__name__}")
    path = Path(path)
    with atomic_write(path) as f:
        torch.save(state, f)
    return path


def verify_zip(path: str | Path, what: str) -> None:
    """Raise `CorruptFileError` unless ``path`` is a whole zip archive whose records all match
    their CRC (torch checkpoints and numpy ``.npz`` files are zip archives)."""
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise CorruptFileError(path, f"{what} of 0 bytes")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != _ZIP_MAGIC:
        raise CorruptFileError(path, f"not a {what}: it does not start like one")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise CorruptFileError(path, f"{what} cut short or damaged: {err}") from err
    if bad is not None:
        raise CorruptFileError(path, f"{what} damaged: record {bad!r} fails its CRC check")


def load_checkpoint(path: str | Path, map_location: str | torch.device | None = "cpu") -> dict:
    """Read a checkpoint written by `save_checkpoint` (tensors moved to ``map_location``).

    Raises FileNotFoundError when there is no file, `CorruptFileError` when it cannot be read."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    verify_zip(path, "checkpoint")
    try:
        # weights_only=False: checkpoints carry numpy/python RNG states and other plain objects.
        state = torch.load(path, map_location=map_location, weights_only=False)
    except (RuntimeError, EOFError, ValueError, KeyError, AttributeError, ImportError,
            MemoryError, OSError) as err:
        if isinstance(err, RuntimeError) and "device" in str(err).lower():
            raise  # a CUDA checkpoint opened without CUDA is not a corrupt file
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise CorruptFileError(path, f"checkpoint does not unpickle: {first}") from err
    except Exception as err:  # pickle.UnpicklingError and the like
        raise CorruptFileError(path, f"checkpoint does not unpickle: {type(err).__name__}"
                               ) from err
    if not isinstance(state, dict):
        raise CorruptFileError(path, f"expected a checkpoint dict, found {type(state).__name__}")
    return state


def set_aside(path: str | Path) -> Path:
    """Rename a bad file to ``<name>.corrupt`` (``.corrupt-2``, ... if taken); returns the new
    path. Listing and pruning ignore it; nothing deletes it."""
    path = Path(path)
    target = path.with_name(path.name + CORRUPT_SUFFIX)
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}{CORRUPT_SUFFIX}-{n}")
    path.rename(target)
    return target


def load_newest_good(
    run_dir: str | Path,
    load: Callable[[Path], T],
    set_aside_bad: bool = True,
) -> tuple[T, Path] | None:
    """``(load(path), path)`` of the newest checkpoint of ``run_dir`` that loads, or None when
    the run has no checkpoint.

    ``load`` reads a checkpoint (and whatever belongs to it) and raises `CorruptFileError` for a
    bad file, which may be the checkpoint or a file beside it. Each bad file is named in a
    `CheckpointFallbackWarning` and, with ``set_aside_bad``, renamed by `set_aside` (pass False
    for readers that must not change the run folder); then the next older checkpoint is tried.
    When every checkpoint is bad, `CorruptFileError` is raised for the newest one."""
    found = list_checkpoints(run_dir)
    first_error: CorruptFileError | None = None
    for _, path in reversed(found):
        try:
            return load(path), path
        except CorruptFileError as err:
            first_error = first_error or err
            action = "skipped"
            if set_aside_bad and err.path.exists():
                action = f"moved aside to {set_aside(err.path).name}"
            warnings.warn(f"{err}; {action}, trying the previous checkpoint",
                          CheckpointFallbackWarning, stacklevel=2)
    if first_error is not None:
        raise CorruptFileError(first_error.path, f"{first_error.problem}; no older checkpoint "
                               f"of {run_dir} could be read either")
    return None


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of every finished checkpoint of a run, by increasing step."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        match = _NAME.match(p.name)
        if match and p.is_file():
            found.append((int(match.group(1)), p))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint with the highest step in ``run_dir/checkpoints``, or None when there is none.

    Temporary files left by a save that was killed are ignored."""
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def prune_checkpoints(run_dir: str | Path, keep: int = 2) -> list[Path]:
    """Delete all but the ``keep`` newest checkpoints; returns the deleted paths."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    old = [p for _, p in list_checkpoints(run_dir)[:-keep]]
    for p in old:
        p.unlink(missing_ok=True)
    return old


def capture_rng_state() -> dict[str, Any]:
    """The torch (CPU and CUDA), numpy (global) and python ``random`` states."""
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Restore what `capture_rng_state` captured (CUDA states only where CUDA is present)."""
    torch.set_rng_state(state["torch"].cpu())
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        cuda_states = state["cuda"]
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([s.cpu() for s in cuda_states])
