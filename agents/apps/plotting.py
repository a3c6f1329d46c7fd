"""Learning curves from run folders: mean over seeds with a spread band, x = env steps.

Each run folder holds ``metrics.jsonl`` (one JSON object per log call with ``"step"``) and
``config.json`` (see ``drp_models.runtime.run_folder``). Runs are grouped into curves by their
folder name with the seed suffix removed (``drp-reach-seed2`` -> ``drp-reach``), or by config fields
(``label_by="variant"``, ``"variant,env_id"``, or any callable ``(run_dir, config) -> str``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from drp_models.runtime.atomic_write import atomic_write
from drp_models.runtime.figures import pyplot
from drp_models.runtime.run_folder import CONFIG_FILE, METRICS_FILE, read_metrics

_SEED_SUFFIX = re.compile(r"[-_.](?:seed|s)[-_=]?\d+$")
BANDS = ("minmax", "std", "none")


def strip_seed(name: str) -> str:
    """A run name without its seed suffix: ``drp-reach-seed0`` / ``drp_reach_s1`` -> the stem."""
    return _SEED_SUFFIX.sub("", name) or name


def find_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Run folders (those holding metrics.jsonl) at or below each path, in sorted order."""
    runs: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise ValueError(f"no such run folder: {path}")
        if (path / METRICS_FILE).is_file():
            runs.append(path)
        else:
            runs.extend(sorted(p.parent for p in path.rglob(METRICS_FILE)))
    return list(dict.fromkeys(runs))


def _config(run: Path) -> dict:
    path = run / CONFIG_FILE
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}


def _lookup(config: dict, key: str) -> object | None:
    value: object = config
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def check_label_by(runs: list[Path], label_by: str | Callable[[Path, dict], str]) -> None:
    """Refuse config keys of ``label_by`` that no run's config.json holds (a typo would
    otherwise fall back to the run names without a word)."""
    if callable(label_by) or label_by == "name":
        return
    configs = [_config(run) for run in runs]
    missing = [key.strip() for key in label_by.split(",")
               if all(_lookup(config, key.strip()) is None for config in configs)]
    if missing:
        known = sorted({key for config in configs for key in config})
        raise ValueError(f"--label-by: no run's config has {', '.join(map(repr, missing))}; "
                         f"use 'name' or config keys such as {', '.join(known) or '(none)'}")


def output_path(out_png: str | Path) -> Path:
    """Where a figure asked for at ``out_png`` is written: ``.png`` is added when the name has
    no suffix; an existing folder is refused."""
    out = Path(out_png)
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give the image file to write, e.g. "
                         f"{out / 'curves.png'}")
    return out if out.suffix else out.with_name(out.name + ".png")


def run_label(run: Path, label_by: str | Callable[[Path, dict], str] = "name") -> str:
    """The curve a run belongs to: its name without seed, or config fields joined by ``/``."""
    config = _config(run)
    if callable(label_by):
        return str(label_by(run, config))
    if label_by == "name":
        return strip_seed(run.name)
    parts = []
    for key in label_by.split(","):
        value = _lookup(config, key.strip())
        parts.append(str(value) if value is not None else strip_seed(run.name))
    return "/".join(parts)


def run_curve(run: Path, metric: str, x: str = "step") -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of every entry of ``run`` that has a finite ``metric``, sorted by x; the last
    entry wins when a step was logged twice."""
    points: dict[float, float] = {}
    for entry in read_metrics(run):
        value = entry.get(metric)
        if value is None or x not in entry:
            continue
        points[float(entry[x])] = float(value)
    steps = np.array(sorted(points), dtype=float)
    return steps, np.array([points[s] for s in steps], dtype=float)


def aggregate(curves: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Seeds' curves on the union of their x values (each interpolated inside its own range):
    ``x, mean, std, min, max, n`` (n: seeds covering each x)."""
    grid = np.unique(np.concatenate([c[0] for c in curves]))
    table = np.full((len(curves), len(grid)), np.nan)
    for i, (xs, ys) in enumerate(curves):
        inside = (grid >= xs[0]) & (grid <= xs[-1])
        table[i, inside] = np.interp(grid[inside], xs, ys)
    n = np.sum(~np.isnan(table), axis=0)
    return {
        "x": grid,
        "mean": np.nanmean(table, axis=0),
        "std": np.nanstd(table, axis=0),
        "min": np.nanmin(table, axis=0),
        "max": np.nanmax(table, axis=0),
        "n": n,
    }


def plot_runs(
    logdirs: list[str | Path],
    out_png: str | Path,
    metric: str = "eval/score",
    label_by: str | Callable[[Path, dict], str] = "name",
    band: str = "minmax",
    x: str = "step",
    title: str | None = None,
) -> Path:
    """Plot ``metric`` against env steps, one curve (mean over seeds + band) per group.

    Args:
        logdirs: run folders, or folders holding run folders.
        out_png: the image to write (parent folders are created; ``.png`` is added to a
            name without a suffix, and the path written is returned).
        metric: the metrics.jsonl key to plot.
        label_by: ``"name"`` (folder name without seed), config key(s) such as ``"variant"`` or
            ``"variant,env_id"`` (dotted keys reach nested fields), or a callable.
        band: ``"minmax"`` (min-max over seeds), ``"std"`` (mean +- one std) or ``"none"``.
        x: the metrics.jsonl key for the x axis (env steps).
        title: figure title (default: the metric).

    Raises:
        ValueError: no run folder found, no run logged ``metric``, a ``label_by`` key no run
            has, or ``out_png`` is a folder.
    """
    if band not in BANDS:
        raise ValueError(f"band must be one of {BANDS}, got {band!r}")
    out = output_path(out_png)
    runs = find_runs(logdirs)
    if not runs:
        raise ValueError(f"no run folders (with {METRICS_FILE}) under {list(map(str, logdirs))}")
    check_label_by(runs, label_by)
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for run in runs:
        curve = run_curve(run, metric, x)
        if len(curve[0]):
            groups.setdefault(run_label(run, label_by), []).append(curve)
    if not groups:
        seen = sorted({k for run in runs for e in read_metrics(run) for k in e} - {"step", "time"})
        raise ValueError(f"no run logged {metric!r}; metrics found: {seen}")

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for label, curves in sorted(groups.items()):
        stats = aggregate(curves)
        seeds = len(curves)
        (line,) = ax.plot(stats["x"], stats["mean"], label=f"{label} ({seeds} seed"
                          + ("s)" if seeds != 1 else ")"))
        if band != "none" and seeds > 1:
            low, high = (
                (stats["min"], stats["max"])
                if band == "minmax"
                else (stats["mean"] - stats["std"], stats["mean"] + stats["std"])
            )
            ax.fill_between(stats["x"], low, high, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("env steps" if x == "step" else x)
    ax.set_ylabel(metric)
    ax.set_title(title or metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in fig.canvas.get_supported_filetypes():
        plt.close(fig)
        raise ValueError(f"--out {out}: matplotlib cannot write {fmt!r} files; supported: "
                         f"{', '.join(sorted(fig.canvas.get_supported_filetypes()))}")
    with atomic_write(out) as f:
        fig.savefig(f, format=fmt)
    plt.close(fig)
    return out
