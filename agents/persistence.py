"""Saving and restoring a fine-tuning run: checkpoint files, pruning, and the restore of counters.

A run folder's ``checkpoints/`` holds ``step-<env_steps>.pt`` (models, optimizers, RNG states,
counters: :func:`finetuner_state`) beside ``replay-<env_steps>.npz`` (the replay buffer); the
newest two pairs are kept. :class:`agents.finetuner.Finetuner` calls these functions from its
``save`` and ``load``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.replay import ReplayBuffer
from drp_models.checkpoint import (
    capture_rng_state,
    checkpoint_path,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)

if TYPE_CHECKING:
    from agents.finetuner import Finetuner

CHECKPOINT_FORMAT = "drp-finetune"
KEEP_CHECKPOINTS = 2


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


def read_run(path: str | Path) -> tuple[dict[str, Any], Path, Path | None]:
    """(checkpoint state, checkpoint file, run folder or None) of a checkpoint file or folder."""
    path = Path(path)
    logdir = None
    if path.is_dir():
        logdir = path
        found = latest_checkpoint(path)
        if found is None:
            raise ValueError(f"{path} holds no checkpoint (expected checkpoints/step-*.pt)")
        path = found
    state = load_checkpoint(path, map_location="cpu")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a DRP fine-tuning checkpoint")
    if logdir is None and path.parent.name == "checkpoints":
        logdir = path.parent.parent
    return state, path, logdir


def restore_run(ft: Finetuner, state: dict[str, Any], replay_path: Path | None) -> None:
    """Load a checkpoint's weights, optimizers, counters and RNG states into ``ft``.

    ``replay_path`` None leaves the replay empty and marks ``ft`` as evaluation-only."""
    ft.world_model.load_state_dict_all(state["world_model"])
    ft.behavior.load_state_dict_all(state["behavior"])
    if replay_path is not None:
        ft.replay = ReplayBuffer.load(replay_path)
    else:
        ft._without_replay = True
    ft.env_steps = int(state["env_steps"])
    ft.updates = int(state["updates"])
    ft.episodes = int(state["episodes"])
    ft.warmed_up = bool(state["warmed_up"])
    ft._credit = int(state["credit"])
    ft._action_rng.bit_generator.state = state["action_rng"]
    restore_rng_state(state["rng"])
