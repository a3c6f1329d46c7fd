"""Saving and reading a fine-tuning run's files: checkpoint files, pruning, the decoding of a
stored run, and the check of the arguments a run is resumed with.

A run folder's ``checkpoints/`` holds ``step-<env_steps>.pt`` (models, optimizers, RNG states,
counters: what :class:`agents.run.finetuner.Finetuner` gives as its checkpoint state) beside
``replay-<env_steps>.npz`` (the replay buffer); the newest two pairs are kept. The run builds
its state and restores itself from one; these functions only write, read and compare files and
dictionaries, and import nothing of the run.

Reading a run folder takes its newest checkpoint whose files both load: a checkpoint or replay
file that is cut short or damaged is set aside (``<name>.corrupt``) with a warning naming it, and
the previous pair is used (`drp_models.runtime.checkpoint.load_newest_good`).

Resuming with arguments that differ from the stored run (`resume_changes`) is an error listing
the differences, except for the bookkeeping fields of :data:`APPLIED_ON_RESUME`, which the run
applies and records in its ``resume_changes`` (config.json and the checkpoints).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from agents.model.config import FinetuneConfig, canonical_names
from agents.model.variants import Variant, get_variant
from agents.run.replay import ReplayBuffer
from drp_models.overrides import flatten, override
from drp_models.runtime.checkpoint import (
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    load_newest_good,
    save_checkpoint,
)

CHECKPOINT_FORMAT = "drp-finetune"
KEEP_CHECKPOINTS = 2
# FinetuneConfig fields a resumed run takes from the new arguments: they change when the run
# logs, evaluates and saves, not what it learns.
APPLIED_ON_RESUME = ("eval_every", "eval_episodes", "eval_video", "log_every", "checkpoint_every")
_LISTED = 8  # differences spelled out in an error; the rest are counted


class ResumeMismatchError(ValueError):
    """A run folder is resumed with arguments that contradict the stored run; ``problems``
    lists the differences."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = list(problems or [])


def replay_file_name(env_steps: int) -> str:
    """The replay file saved beside the checkpoint of ``env_steps``."""
    return f"replay-{int(env_steps):09d}.npz"


def save_run(state: dict[str, Any], replay: ReplayBuffer, path: str | Path | None,
             logdir: Path | None) -> Path:
    """Write a run's checkpoint ``state`` (its ``env_steps`` among the entries) and its
    ``replay`` to ``path`` (None: the run folder's ``checkpoints/step-<env_steps>.pt``); prune
    old ones in the run folder ``logdir``. The file records its format and its replay file."""
    env_steps = int(state["env_steps"])
    if path is None:
        if logdir is None:
            raise ValueError("save() needs a path when the Finetuner has no logdir")
        path = checkpoint_path(logdir, env_steps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    replay_file = replay_file_name(env_steps)
    replay.save(path.parent / replay_file)
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, **state, "replay_file": replay_file})
    if logdir is not None and path.parent == logdir / "checkpoints":
        prune_checkpoints(logdir, KEEP_CHECKPOINTS)
    return path


def prune_checkpoints(logdir: Path, keep: int = KEEP_CHECKPOINTS) -> None:
    """Delete all but the newest ``keep`` checkpoints of a run folder, and their replays."""
    found = list_checkpoints(logdir)
    kept = found[-keep:]
    keep_replays = {replay_file_name(step) for step, _ in kept}
    for _, p in found[:-keep]:
        p.unlink(missing_ok=True)
    folder = Path(logdir) / "checkpoints"
    for p in folder.glob("replay-*.npz"):
        if p.name not in keep_replays:
            p.unlink(missing_ok=True)


def read_run(path: str | Path, with_replay: bool = True, set_aside_bad: bool = True
             ) -> tuple[dict[str, Any], Path, Path | None, ReplayBuffer | None]:
    """(checkpoint state, checkpoint file, run folder or None, replay or None) of a checkpoint
    file or of a run folder.

    A folder gives its newest checkpoint whose files load (see the module docstring; with
    ``set_aside_bad`` False bad files are skipped but not renamed, for readers such as
    ``drp eval`` that must not change the folder). A file is read as it is: no fallback.
    ``with_replay=False`` reads no replay."""
    path = Path(path)

    def load(ckpt: Path) -> tuple[dict[str, Any], ReplayBuffer | None]:
        state = load_checkpoint(ckpt, map_location="cpu")
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt} is not a DRP fine-tuning checkpoint")
        replay = ReplayBuffer.load(ckpt.parent / state["replay_file"]) if with_replay else None
        return state, replay

    if path.is_dir():
        found = load_newest_good(path, load, set_aside_bad=set_aside_bad)
        if found is None:
            raise ValueError(f"{path} holds no checkpoint (expected checkpoints/step-*.pt)")
        (state, replay), ckpt = found
        return state, ckpt, path, replay
    state, replay = load(path)
    logdir = path.parent.parent if path.parent.name == "checkpoints" else None
    return state, path, logdir, replay


def run_folder_of(path: str | Path) -> Path | None:
    """The run folder of a checkpoint file or a run folder (None: a file outside one)."""
    path = Path(path)
    if path.is_dir():
        return path
    return path.parent.parent if path.parent.name == "checkpoints" else None


def stored_run_arguments(state: dict[str, Any]) -> dict[str, Any]:
    """The arguments a checkpoint ``state`` was built with, as the ``Finetuner`` constructor
    takes them: env_id, config, variant, pretrained_model (the bundle's architecture, its
    weights still to load), seed, num_envs, pretrained_source."""
    model = None
    if state["model_config"] is not None:
        from drp_models.config import config_from_dict
        from drp_models.model import DRPModel

        model = DRPModel(config_from_dict(state["model_config"]))
    return {"env_id": state["env_id"], "config": FinetuneConfig.from_dict(state["config"]),
            "variant": get_variant(state["variant"]), "pretrained_model": model,
            "seed": state["seed"], "num_envs": state["num_envs"],
            "pretrained_source": state.get("pretrained_source")}


def model_config_entry(model: Any) -> dict[str, Any] | None:
    """What a checkpoint records of a pre-trained model's architecture (None without one)."""
    if model is None:
        return None
    from drp_models.config import config_to_dict

    return config_to_dict(model.config)


def _same_pretrained(stored: str | None, given: Any) -> bool:
    """Whether ``given`` (a name, a path or a `PretrainedInfo`) names the run's weights."""
    from drp_models.pretrained import read_pretrained

    if stored is None:
        return False
    if str(stored) == str(getattr(given, "source", given)):
        return True
    try:
        return read_pretrained(stored).folder.resolve() == read_pretrained(given).folder.resolve()
    except (FileNotFoundError, ValueError):
        return False


class StoredRun(Protocol):
    """What the check of resume arguments reads of a run just loaded."""

    env_id: str
    config: FinetuneConfig
    variant: Variant
    seed: int
    num_envs: int
    pretrained_source: str | None
    logdir: Path | None


def resume_changes(
    run: StoredRun,
    pretrained: str | Path | None = None,
    preset: str | None = None,
    seed: int | None = None,
    num_envs: int | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, tuple[Any, Any]]:
    """The config changes to apply to ``run`` (just loaded) for the arguments given to
    resume it, as ``{field: (stored, given)}``; only :data:`APPLIED_ON_RESUME` fields can be
    among them.

    An argument left as None is not compared. ``preset`` compares the whole config it gives
    (with ``overrides``); without it only the ``overrides`` fields are. Any other difference
    raises `ResumeMismatchError` listing every one."""
    problems: list[str] = []
    if seed is not None and int(seed) != run.seed:
        problems.append(f"seed: run {run.seed}, given {seed}")
    if num_envs is not None and int(num_envs) != run.num_envs:
        problems.append(f"num_envs: run {run.num_envs}, given {num_envs}")
    if (pretrained is not None and run.variant.pretrained
            and not _same_pretrained(run.pretrained_source, pretrained)):
        given = getattr(pretrained, "source", pretrained)
        problems.append(f"pretrained: run {run.pretrained_source}, given {given}")
    overrides = canonical_names(dict(overrides or {}))  # performance.amp for amp
    stored = flatten(run.config.to_dict())  # dotted keys, as overrides name them
    if preset is not None:
        given = flatten(FinetuneConfig.for_env(run.env_id, preset, **overrides).to_dict())
        compared = sorted(given)
    else:
        given = flatten(override(run.config, overrides, where="").to_dict())
        compared = sorted(overrides)
    applied: dict[str, tuple[Any, Any]] = {}
    fields = []
    for name in compared:
        if given[name] == stored[name]:
            continue
        if name in APPLIED_ON_RESUME:
            applied[name] = (stored[name], given[name])
        else:
            fields.append(f"{name}: run {stored[name]!r}, given {given[name]!r}")
    if fields:
        where = f" (from --preset {preset})" if preset is not None else ""
        listed = "; ".join(fields[:_LISTED])
        more = f"; and {len(fields) - _LISTED} more" if len(fields) > _LISTED else ""
        problems.append(f"config{where}: {listed}{more}")
    if problems:
        raise ResumeMismatchError(
            f"{run.logdir} holds a run that these arguments contradict ({'; '.join(problems)}): "
            "leave them out to resume it as it is, pass the run's values (its config.json), or "
            "use another --logdir", problems)
    return applied
