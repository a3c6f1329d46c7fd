"""What keeps a path from being an output folder or an output file, said in one sentence.

Every command checks its output paths with these before any work starts (``drp preview``,
``drp finetune --logdir``, ``drp eval --video``, ...), and
:func:`drp_models.runtime.atomic_write.ensure_folder` words its error with them, so that an
output folder that is a file, or lies under one, is one line naming the path wherever it is met.
"""

from __future__ import annotations

from pathlib import Path


def _file_above(path: Path) -> Path | None:
    """The nearest existing parent of ``path`` when it is not a folder (None otherwise)."""
    for parent in path.parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def folder_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be (or become) a folder to write in, or None when it can: it is a
    file, or it lies under one."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"{path} is a file, not a folder"
    above = _file_above(path)
    if above is not None:
        return f"{path} lies under {above}, which is a file, not a folder"
    return None


def file_problem(path: str | Path, example: str = "out") -> str | None:
    """Why ``path`` cannot be written as a file, or None when it can: it is a folder (the
    message suggests ``<path>/<example>``), or its folder cannot be made."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder; give a file name, e.g. {path / example}"
    above = _file_above(path)
    if above is not None:
        return f"{path} lies under {above}, which is a file, not a folder"
    return None


__all__ = ["file_problem", "folder_problem"]
