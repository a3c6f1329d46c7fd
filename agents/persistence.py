"""Saving and restoring a fine-tuning run: checkpoint files, pruning, the restore of counters,
and the check of the arguments a run is resumed with.

A run folder's ``checkpoints/`` holds ``step-<env_steps>.pt`` (models, optimizers, RNG states,
counters: :func:`finetuner_state`) beside ``replay-<env_steps>.npz`` (the replay buffer); the
newest two pairs are kept. :class:`agents.finetuner.Finetuner` calls these functions from its
``save``, ``load`` and ``from_env``.

Reading a run folder takes its newest checkpoint whose files both load: a checkpoint or replay
file that is cut short or damaged is set aside (``<name>.corrupt``) with a warning naming it, and
the previous pair is used (`drp_models.runtime.checkpoint.load_newest_good`).

:func:`load_run` (:meth:`agents.finetuner.Finetuner.load`) rebuilds a run from its newest
checkpoint. Resuming with arguments that differ from the stored run (`resume_changes`) is an
error listing the differences, except for the bookkeeping fields of :data:`APPLIED_ON_RESUME`,
which are applied and recorded in the run's ``resume_changes`` (config.json and the
checkpoints).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.config import FinetuneConfig
from agents.replay import ReplayBuffer
from agents.variants import get_variant
from drp_models.overrides import flatten, override
from drp_models.runtime.checkpoint import (
    capture_rng_state,
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    load_newest_good,
    restore_rng_state,
    save_checkpoint,
)
from drp_models.runtime.device import parse_device
from drp_models.runtime.run_lock import RunLock

if TYPE_CHECKING:
    from agents.finetuner import Finetuner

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


def finetuner_state(ft: Finetuner, replay_file: str) -> dict[str, Any]:
    """Everything a checkpoint holds besides the replay (which lives in ``replay_file``)."""
    pre = ft.world_model.pretrained
    model_config = None
    if pre is not None:
        from drp_models.config import config_to_dict

        model_config = config_to_dict(pre.config)
    return {
        "format": CHECKPOINT_FORMAT,
        "env_id": ft.env_id,
        "variant": ft.variant.name,
        "config": ft.config.to_dict(),
        "model_config": model_config,
        "pretrained_source": ft.pretrained_source,
        "seed": ft.seed,
        "num_envs": ft.num_envs,
        "world_model": ft.world_model.state_dict_all(),
        "behavior": ft.behavior.state_dict_all(),
        "env_steps": ft.env_steps,
        "updates": ft.updates,
        "episodes": ft.episodes,
        "warmed_up": ft.warmed_up,
        "credit": ft._credit,
        "action_rng": ft._action_rng.bit_generator.state,
        "rng": capture_rng_state(),
        "replay_file": replay_file,
        "resume_changes": list(getattr(ft, "resume_changes", [])),
    }


def save_run(ft: Finetuner, path: str | Path | None = None) -> Path:
    """Write a checkpoint of ``ft`` and its replay; prune old ones in the run folder."""
    if path is None:
        if ft.logdir is None:
            raise ValueError("save() needs a path when the Finetuner has no logdir")
        path = checkpoint_path(ft.logdir, ft.env_steps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    replay_file = replay_file_name(ft.env_steps)
    ft.replay.save(path.parent / replay_file)
    save_checkpoint(path, finetuner_state(ft, replay_file))
    if ft.logdir is not None and path.parent == ft.logdir / "checkpoints":
        prune_checkpoints(ft.logdir, KEEP_CHECKPOINTS)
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


def load_run(cls: type[Finetuner], path: str | Path, device: Any = None,
             with_replay: bool = True) -> Finetuner:
    """The run of ``cls`` a checkpoint file or a run folder holds (see
    :meth:`agents.finetuner.Finetuner.load`), its folder locked when its replay is read."""
    device = parse_device(device)
    given = Path(path)
    folder = given if given.is_dir() else (
        given.parent.parent if given.parent.name == "checkpoints" else None)
    lock = RunLock(folder) if with_replay and folder is not None else None
    try:
        state, path, logdir, replay = read_run(path, with_replay=with_replay,
                                               set_aside_bad=lock is not None)
        variant = get_variant(state["variant"])
        config = FinetuneConfig.from_dict(state["config"])
        model = None
        if state["model_config"] is not None:
            from drp_models.config import config_from_dict
            from drp_models.model import DRPModel

            model = DRPModel(config_from_dict(state["model_config"]))
        ft = cls(state["env_id"], config, variant, model, seed=state["seed"], logdir=logdir,
                 num_envs=state["num_envs"], device=device,
                 pretrained_source=state.get("pretrained_source"))
        restore_run(ft, state, replay)
    except BaseException:
        if lock is not None:
            lock.release()
        raise
    ft._run_lock = lock
    return ft


def restore_run(ft: Finetuner, state: dict[str, Any], replay: ReplayBuffer | None) -> None:
    """Load a checkpoint's weights, optimizers, counters and RNG states into ``ft``.

    ``replay`` None leaves the replay empty and marks ``ft`` as evaluation-only."""
    ft.world_model.load_state_dict_all(state["world_model"])
    ft.behavior.load_state_dict_all(state["behavior"])
    if replay is not None:
        ft.replay = replay
    else:
        ft._without_replay = True
    ft.env_steps = int(state["env_steps"])
    ft.updates = int(state["updates"])
    ft.episodes = int(state["episodes"])
    ft.warmed_up = bool(state["warmed_up"])
    ft._credit = int(state["credit"])
    ft._action_rng.bit_generator.state = state["action_rng"]
    ft.resume_changes = list(state.get("resume_changes", []))
    restore_rng_state(state["rng"])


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


def resume_changes(
    ft: Finetuner,
    pretrained: str | Path | None = None,
    preset: str | None = None,
    seed: int | None = None,
    num_envs: int | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, tuple[Any, Any]]:
    """The config changes to apply to ``ft`` (a run just loaded) for the arguments given to
    resume it, as ``{field: (stored, given)}``; only :data:`APPLIED_ON_RESUME` fields can be
    among them.

    An argument left as None is not compared. ``preset`` compares the whole config it gives
    (with ``overrides``); without it only the ``overrides`` fields are. Any other difference
    raises `ResumeMismatchError` listing every one."""
    problems: list[str] = []
    if seed is not None and int(seed) != ft.seed:
        problems.append(f"seed: run {ft.seed}, given {seed}")
    if num_envs is not None and int(num_envs) != ft.num_envs:
        problems.append(f"num_envs: run {ft.num_envs}, given {num_envs}")
    if (pretrained is not None and ft.variant.pretrained
            and not _same_pretrained(ft.pretrained_source, pretrained)):
        given = getattr(pretrained, "source", pretrained)
        problems.append(f"pretrained: run {ft.pretrained_source}, given {given}")
    overrides = dict(overrides or {})
    stored = flatten(ft.config.to_dict())  # dotted keys, as overrides name them
    if preset is not None:
        given = flatten(FinetuneConfig.for_env(ft.env_id, preset, **overrides).to_dict())
        compared = sorted(given)
    else:
        given = flatten(override(ft.config, overrides, where="").to_dict())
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
            f"{ft.logdir} holds a run that these arguments contradict ({'; '.join(problems)}): "
            "leave them out to resume it as it is, pass the run's values (its config.json), or "
            "use another --logdir", problems)
    return applied


def apply_resume_changes(ft: Finetuner, changes: dict[str, tuple[Any, Any]]) -> None:
    """Set the fields `resume_changes` allowed on ``ft.config`` and record each one (env step,
    field, old and new value) in ``ft.resume_changes``, which checkpoints and config.json keep."""
    records = list(getattr(ft, "resume_changes", []))
    for name, (old, new) in sorted(changes.items()):
        setattr(ft.config, name, new)
        records.append({"env_step": ft.env_steps, "field": name, "from": old, "to": new})
    ft.resume_changes = records
