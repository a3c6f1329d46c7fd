"""DRP fine-tuning (Algorithm 2): collect with the actor, fine-tune the stack, learn the policy.

``Finetuner.train`` is the loop of Algorithm 2::

    for every env step:
        z_t ~ q(z_t | z_{t-1}, a^agg_{t-1}, o_t); s_t ~ q(s_t | s_{t-1}, a_{t-1}, z_t)   (line 7)
        a_t ~ pi(a_t | s_t)            (random actions during the prefill)           (line 8)
        add {o_t, a_t, r_t} to the replay buffer                                      (line 9)
        every train_every steps (after prefill and warm-up updates), one update:
            Deconstruct fine-tuning, L_MAE^ft (Eq. 7)                             (lines 10-12)
            Recompose fine-tuning, L_dyn^ft (Eq. 8)                               (lines 13-15)
            Action-Specific Dynamics Model, L_action (Eq. 9)                      (lines 16-18)
            imagine, lambda-returns, critic, actor (Eq. 10-12)                    (lines 19-23)

Lines 7-9 are the driver's (:mod:`agents.run.driver`: vector env, autoreset, episode statistics, the
prefill hand-off); :meth:`Finetuner.act` is lines 7-8 for a batch of envs. The loop owns the
run's state (counters, generators, replay, lock, logger): the modules around it receive what
they need and return what they make. The parts of a new run and the checks it passes:
:mod:`agents.run.setup` and :mod:`agents.run.checks`; checkpoint files:
:mod:`agents.run.persistence`.

Run folder (``logdir``): config.json, metrics.jsonl + TensorBoard
(drp_models.runtime.run_folder.RunLogger), ``videos/eval-<step>.mp4``,
``checkpoints/step-<step>.pt`` (models, optimizers, RNG states, counters) beside
``checkpoints/replay-<step>.npz``. ``Finetuner.from_env`` on a logdir that holds a checkpoint
resumes it: same step counter, same replay; the interrupted episode is not continued (a new one
starts, marked is_first in the replay).

With ``num_envs > 1`` a vector step adds up to ``num_envs`` env steps, so ``train(steps)`` may
end up to ``num_envs - 1`` steps past ``steps``. An env step is an action taken: the reset step
of the next-step autoreset is stored (is_first) but not counted.
"""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

import drp_envs  # noqa: F401  (registers the DRP/* ids)
from agents.model.behavior import ActorCritic
from agents.model.config import FinetuneConfig
from agents.model.variants import Variant, get_variant
from agents.model.world_model import WorldModel
from agents.run.checks import check_env, check_run_arguments, token_spec_for
from agents.run.driver import Driver, make_env
from agents.run.evaluation import run_episodes
from agents.run.memory import check_update_memory
from agents.run.persistence import (
    model_config_entry,
    read_run,
    resume_changes,
    run_folder_of,
    save_run,
    stored_run_arguments,
)
from agents.run.policy import ActorPolicy, ActorState
from agents.run.replay import ReplayBuffer
from agents.run.setup import new_run_model
from drp_models.pretrained import PretrainedInfo
from drp_models.runtime.allocator import keep_freed_memory
from drp_models.runtime.checkpoint import capture_rng_state, latest_checkpoint, restore_rng_state
from drp_models.runtime.device import default_device, parse_device
from drp_models.runtime.inplace import inplace_activations
from drp_models.runtime.run_lock import RunLock, RunLockedError
from drp_models.runtime.stop_signals import stop_on_signals, stop_requested


class Finetuner:
    """The fine-tuning run: env(s), world model, actor-critic, replay, logging, checkpoints.

    Build it with :meth:`from_env` (or :meth:`load`), then call :meth:`train` and
    :meth:`evaluate`. Building checks the environment and the model against the variant
    (:func:`agents.run.checks.check_env`) and raises ``ValueError`` before any training.
    """

    def __init__(
        self,
        env_id: str,
        config: FinetuneConfig,
        variant: Variant,
        pretrained_model: torch.nn.Module | None,
        seed: int = 0,
        logdir: str | Path | None = None,
        num_envs: int = 1,
        device: torch.device | str | None = None,
        pretrained_source: str | None = None,
    ) -> None:
        check_run_arguments(seed, num_envs)
        if not isinstance(config, FinetuneConfig):
            raise ValueError(f"config must be a FinetuneConfig, got {type(config).__name__}")
        self.env_id, self.config, self.variant = env_id, config, variant
        self.seed, self.num_envs = int(seed), int(num_envs)
        self.logdir = Path(logdir) if logdir is not None else None
        self.device = torch.device(device) if device is not None else default_device()
        if config.performance.keep_freed_memory:
            keep_freed_memory(self.device)
        self.pretrained_source = pretrained_source
        # the env extracts the tokens the DAE was trained on
        self.token_spec = token_spec_for(config, pretrained_model)
        self.env_kwargs: dict[str, Any] = ({} if self.token_spec is None
                                           else self.token_spec.env_kwargs())
        torch.manual_seed(self.seed)
        np.random.seed(self.seed)
        # The evaluation env doubles as the check that the env emits what the variant reads.
        try:
            self.eval_env = make_env(env_id, self.env_kwargs, config.eval_episode_steps)
        except ValueError as err:
            if not self.env_kwargs:
                raise
            raise ValueError(
                f"variant {variant.name!r} needs gym.make({env_id!r}, **{self.env_kwargs}) "
                f"(an environment that extracts {variant.name} atomic actions): {err}"
            ) from err
        check_env(self.eval_env, env_id, config, variant, pretrained_model,
                  pretrained_source or "")
        self.observation_space = space = self.eval_env.observation_space
        self.action_space = self.eval_env.action_space
        self.action_dim = int(self.action_space.shape[0])
        if pretrained_model is not None:
            pretrained_model.to(self.device).train()
        self.world_model = WorldModel(config, variant, self.action_dim, pretrained_model,
                                      device=self.device, seed=self.seed)
        self.behavior = ActorCritic(self.world_model.rssm.feature_dim, self.action_dim,
                                    config).to(self.device)
        for module in (self.world_model, self.behavior):
            inplace_activations(module, config.performance.inplace_activations)
        self.replay = ReplayBuffer(config.replay_capacity, space, self.action_dim,
                                   seq_len=config.seq_len, seed=self.seed, num_envs=self.num_envs,
                                   context=self.world_model.context)
        self.env_steps = 0
        self.updates = 0
        self.episodes = 0
        self.warmed_up = False
        self._credit = 0  # env steps not yet paid for by an update (train_every)
        self._action_rng = np.random.default_rng(self.seed)
        self._driver: Driver | None = None
        self._logger = None
        self._last_eval: dict[str, Any] | None = None
        self._without_replay = False  # loaded with with_replay=False: never save or train
        self._run_lock: RunLock | None = None  # from_env / load take it; else the first write
        self.resume_changes: list[dict[str, Any]] = []  # settings changed on resume
        if config.performance.memory_check:  # measured on one sequence, before any env step
            self.memory_estimate = check_update_memory(self.world_model, self.behavior, space)

    @classmethod
    def from_env(
        cls,
        env_id: str,
        pretrained: str | Path | PretrainedInfo | None = None,
        variant: str | None = None,
        preset: str | None = None,
        seed: int | None = None,
        logdir: str | Path | None = None,
        num_envs: int | None = None,
        device: torch.device | str | None = None,
        take_over: bool = False,
        **overrides: Any,
    ) -> Finetuner:
        """A run for ``env_id``; resumed if ``logdir`` holds a checkpoint.

        Every check (unknown variant or device, env without the observations the variant reads,
        a pre-trained folder that is not a DRP checkpoint or does not match the variant, episode
        lengths beyond the task's) raises ``ValueError`` here, before any training.
        ``overrides`` are FinetuneConfig fields (strings are converted). ``variant``,
        ``preset``, ``seed`` and ``num_envs`` default to "drp", "small", 0 and 1 for a new run;
        ``pretrained`` defaults to the weights shipped for the variant.

        A resumed run keeps its stored settings: the arguments given (those left as None are
        not compared) must agree with them, else `agents.run.persistence.ResumeMismatchError`
        lists the differences; logging/evaluation/checkpoint intervals are applied and recorded.
        ``logdir`` is held by the returned run until :meth:`close` (or until the run is
        garbage-collected): another process, or another live run of this process, on the same
        folder is refused with `drp_models.runtime.run_lock.RunLockedError`; ``take_over=True``
        takes the folder from a live run of this process instead (that run can no longer write
        there). A folder that this call made and left empty is removed when it fails.
        """
        v = get_variant("drp" if variant is None else variant)
        check_run_arguments(seed, num_envs)
        config = FinetuneConfig.for_env(env_id, preset or "small", **overrides)
        device = parse_device(device)
        lock = (RunLock(logdir, owner=f"a fine-tuning run of {env_id}", take_over=take_over)
                if logdir is not None else None)
        try:
            if logdir is not None and latest_checkpoint(logdir) is not None:
                lock.release()  # load takes the folder itself, for the run it returns
                ft = cls.load(logdir, device=device)
                try:
                    if ft.env_id != env_id or variant is not None and ft.variant.name != v.name:
                        raise ValueError(
                            f"{logdir} holds a run of {ft.env_id!r} / variant "
                            f"{ft.variant.name!r}, not {env_id!r} / {v.name!r}: use another "
                            "logdir"
                        )
                    ft._apply_resume_changes(resume_changes(ft, pretrained, preset, seed,
                                                            num_envs, overrides))
                except BaseException:
                    ft.close()
                    raise
                return ft
            model, source = new_run_model(v, config, env_id, pretrained, preset, seed, device)
            ft = cls(env_id, config, v, model, seed=0 if seed is None else seed, logdir=logdir,
                     num_envs=1 if num_envs is None else num_envs, device=device,
                     pretrained_source=source)
        except BaseException:
            if lock is not None:
                lock.release()
            raise
        ft._run_lock = lock
        return ft

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = None,
             with_replay: bool = True) -> Finetuner:
        """Rebuild a run from a checkpoint file or from a logdir (its newest good checkpoint:
        a damaged one is set aside with a warning, see `agents.run.persistence.read_run`).

        With its replay (to train on) the run folder is locked for this process until
        :meth:`close`. ``with_replay=False`` skips reading the replay file (enough to evaluate
        the policy; the replay stays empty, so do not resume training from such an instance),
        takes no lock and changes nothing in the folder. A folder that a live run of this
        process holds is refused (`drp_models.runtime.run_lock.RunLockedError`): close that
        run first, or resume through ``from_env(..., take_over=True)``."""
        device = parse_device(device)
        folder = run_folder_of(path)
        lock = RunLock(folder) if with_replay and folder is not None else None
        try:
            state, _, logdir, replay = read_run(path, with_replay=with_replay,
                                                set_aside_bad=lock is not None)
            ft = cls(**stored_run_arguments(state), logdir=logdir, device=device)
            ft._restore(state, replay)
        except BaseException:
            if lock is not None:
                lock.release()
            raise
        if lock is not None:
            lock.owner = f"a fine-tuning run of {ft.env_id}"
        ft._run_lock = lock
        return ft

    def _restore(self, state: dict[str, Any], replay: ReplayBuffer | None) -> None:
        """Load a checkpoint's weights, optimizers, counters and RNG states into this run.

        ``replay`` None leaves the replay empty and marks the run as evaluation-only."""
        self.world_model.load_state_dict_all(state["world_model"])
        self.behavior.load_state_dict_all(state["behavior"])
        if replay is not None:
            self.replay = replay
        else:
            self._without_replay = True
        self.env_steps = int(state["env_steps"])
        self.updates = int(state["updates"])
        self.episodes = int(state["episodes"])
        self.warmed_up = bool(state["warmed_up"])
        self._credit = int(state["credit"])
        self._action_rng.bit_generator.state = state["action_rng"]
        self.resume_changes = list(state.get("resume_changes", []))
        restore_rng_state(state["rng"])

    def checkpoint_state(self) -> dict[str, Any]:
        """Everything a checkpoint holds besides the replay: the run's arguments, models,
        optimizers, counters and RNG states."""
        return {
            "env_id": self.env_id,
            "variant": self.variant.name,
            "config": self.config.to_dict(),
            "model_config": model_config_entry(self.world_model.pretrained),
            "pretrained_source": self.pretrained_source,
            "seed": self.seed,
            "num_envs": self.num_envs,
            "world_model": self.world_model.state_dict_all(),
            "behavior": self.behavior.state_dict_all(),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "warmed_up": self.warmed_up,
            "credit": self._credit,
            "action_rng": self._action_rng.bit_generator.state,
            "rng": capture_rng_state(),
            "resume_changes": list(self.resume_changes),
        }

    def _apply_resume_changes(self, changes: dict[str, tuple[Any, Any]]) -> None:
        """Set the fields `agents.run.persistence.resume_changes` allowed on the config and
        record each one (env step, field, old and new value) in ``resume_changes``, which
        checkpoints and config.json keep."""
        for name, (old, new) in sorted(changes.items()):
            setattr(self.config, name, new)
            self.resume_changes.append({"env_step": self.env_steps, "field": name, "from": old,
                                        "to": new})

    def _hold_folder(self) -> None:
        """Before writing into ``logdir``: the run must hold it. A run built directly (not by
        from_env or load) takes the lock now; one whose folder was taken over
        (``take_over=True``) or whose lock went with :meth:`close` is refused."""
        if self.logdir is None:
            return
        lock = self._run_lock
        if lock is not None and lock.taken_over:
            raise RunLockedError(f"{self.logdir} was taken over by another run of this process "
                                 "(take_over=True): this run no longer writes there")
        if lock is None or not lock.held:
            self._run_lock = RunLock(self.logdir, owner=f"a fine-tuning run of {self.env_id}")

    def _open_logger(self) -> None:
        """Open the run folder's logger (at the first train/log call). Entries logged after the
        current step (by a run killed after its last checkpoint) are dropped."""
        if self.logdir is None or self._logger is not None:
            return
        from drp_models.runtime.run_folder import RunLogger

        self._logger = RunLogger(self.logdir, self.run_config(), resume_step=self.env_steps)

    def run_config(self) -> dict[str, Any]:
        """What config.json records about this run (with torch's thread count, which changes
        the numbers, and the settings changed on resume)."""
        return {"env_id": self.env_id, "variant": self.variant.name, "seed": self.seed,
                "num_envs": self.num_envs, "pretrained": self.pretrained_source,
                "finetune": self.config.to_dict(), "torch_threads": torch.get_num_threads(),
                "resume_changes": list(self.resume_changes)}

    # ----------------------------------------------------------------------- Algorithm 2
    @stop_on_signals
    def train(self, steps: int, progress: bool = True) -> dict[str, Any]:
        """Run Algorithm 2 until ``env_steps`` reaches ``steps`` (total, over resumes).

        SIGINT / SIGTERM end the loop after the current update (the updates still owed, e.g. the
        rest of the warm-up, are kept in the checkpoint and made on resume); the run saves its
        checkpoint and `drp_models.runtime.stop_signals.RunInterrupted` is raised."""
        cfg = self.config
        if self._without_replay:
            raise ValueError("this Finetuner was loaded with with_replay=False: it cannot train")
        self._hold_folder()
        self._open_logger()
        if self._driver is None:
            # a fresh run starts from its seed, a resumed one from a seed of its episode count
            self._driver = Driver(
                self.env_id, self.num_envs, self.env_kwargs, cfg.episode_steps, self.replay,
                self, self._action_rng, seed=self.seed + 10007 * self.episodes)
        driver = self._driver
        start_steps, start_time = self.env_steps, time.time()
        sums: dict[str, float] = defaultdict(float)
        count = 0
        bar = tqdm(total=steps, initial=min(self.env_steps, steps), disable=not progress,
                   desc=f"finetune {self.env_id} [{self.variant.name}]", unit="step")
        while self.env_steps < steps and stop_requested() is None:
            # lines 7-8: random exploration (Table 5) during the prefill, then the actor
            action = driver.actions(acting=self.env_steps >= cfg.prefill)
            before = self.env_steps
            taken, episodes = driver.step(action)  # line 9 (every env's step into the replay)
            self.env_steps += taken
            for stats in episodes:
                self.episodes += 1
                self._log(stats)
            bar.update(taken)
            self._credit += taken
            if self.env_steps >= cfg.prefill and self.replay.num_sequences() > 0:
                todo = 0
                if not self.warmed_up:
                    todo, self.warmed_up, self._credit = cfg.warmup_updates, True, 0
                todo += self._credit // cfg.train_every
                self._credit %= cfg.train_every
                for done in range(todo):  # lines 10-23
                    if stop_requested() is not None:  # a signal: the updates left stay owed
                        self._credit += (todo - done) * cfg.train_every
                        break
                    for k, v in self.update().items():
                        sums[k] += v
                    count += 1
            else:
                self._credit = 0
            if _crossed(before, self.env_steps, cfg.log_every) and count:
                fps = (self.env_steps - start_steps) / max(time.time() - start_time, 1e-9)
                self._log({**{k: v / count for k, v in sums.items()}, "fps": fps,
                           "updates": self.updates})
                sums, count = defaultdict(float), 0
            if _crossed(before, self.env_steps, cfg.eval_every):
                self._evaluate_and_log()
            if _crossed(before, self.env_steps, cfg.checkpoint_every) and self.logdir:
                self.save()
        bar.close()
        if self.logdir is not None:
            self.save()
        elapsed = max(time.time() - start_time, 1e-9)
        return {"env_steps": self.env_steps, "updates": self.updates, "episodes": self.episodes,
                "fps": (self.env_steps - start_steps) / elapsed, "eval": self._last_eval}

    def update(self) -> dict[str, float]:
        """One update of Algorithm 2 (lines 10-23) on a replay batch."""
        batch = self.replay.sample(self.config.batch_size)
        metrics, start = self.world_model.train_step(batch, self.replay.context)  # Eq. 7, 8, 9
        metrics.update(self.behavior.train_step(self.world_model, start))  # Eq. 10-12
        self.updates += 1
        return metrics

    # ------------------------------------------------------------------------------ acting
    def initial_state(self, num_envs: int = 1) -> ActorState:
        """The actor's state before the first observation of ``num_envs`` environments."""
        return ActorState(self.world_model.initial_filter(num_envs),
                          torch.zeros(num_envs, self.action_dim),
                          torch.ones(num_envs, dtype=torch.bool))

    @torch.no_grad()
    def act(self, state: ActorState, obs: dict[str, np.ndarray], sample: bool = False
            ) -> np.ndarray:
        """Lines 7-8 for N envs: filter the observations ``obs`` (values [N, ...]) into
        ``state`` (z_t, s_t) and return a_t ~ pi(a_t | s_t) float32 [N, A] (the actor's mode
        unless ``sample``). ``state`` is advanced in place: a_t becomes its previous action and
        the next observations continue the episodes (set ``is_first`` where one starts)."""
        new = self.world_model.filter_step(state.filter, obs, state.prev_action, state.is_first)
        state.filter.z, state.filter.s = new.z, new.s
        feat = self.world_model.rssm.feature(new.s)
        actor = self.behavior.actor
        action = (actor(feat).sample() if sample else actor.mode(feat)).float().cpu().numpy()
        state.prev_action = torch.as_tensor(action)
        state.is_first = torch.zeros_like(state.is_first)
        return action

    def policy(self) -> ActorPolicy:
        """The actor's mode on one env, recurrent state inside; call ``.reset()`` per episode."""
        return ActorPolicy(self)

    # -------------------------------------------------------------------------- evaluation
    def evaluate(self, episodes: int = 10, video_path: str | Path | None = None,
                 seed: int | None = None) -> dict[str, Any]:
        """Run ``episodes`` episodes with the actor's mode (agents.run.evaluation)."""
        seed = self.seed + 1_000_000 if seed is None else seed
        self.world_model.eval()
        self.behavior.eval()
        try:
            return run_episodes(self.eval_env, self.policy(), episodes=episodes, seed=seed,
                                video_path=video_path)
        finally:
            self.world_model.train()
            self.behavior.train()

    def _evaluate_and_log(self) -> None:
        video = None
        if self.logdir is not None and self.config.eval_video:
            video = self.logdir / "videos" / f"eval-{self.env_steps:09d}.mp4"
        result = self.evaluate(self.config.eval_episodes, video_path=video)
        self._last_eval = result
        metrics = {"eval/score": result["score"], "eval/return": float(np.mean(result["returns"]))}
        if result["success_rate"] is not None:
            metrics["eval/success_rate"] = result["success_rate"]
        self._log(metrics)

    def _log(self, metrics: dict[str, float]) -> None:
        self._hold_folder()
        self._open_logger()
        if self._logger is not None:
            self._logger.log(self.env_steps, metrics)

    # ------------------------------------------------------------------------ checkpoints
    def save(self, path: str | Path | None = None) -> Path:
        """Write a checkpoint (models, optimizers, replay, RNG states, counters); returns it.

        Default: ``<logdir>/checkpoints/step-<env_steps>.pt`` with the replay beside it as
        ``replay-<env_steps>.npz``; older checkpoints beyond the newest two are deleted."""
        if self._without_replay:
            raise ValueError("this Finetuner was loaded with with_replay=False: it cannot save")
        if path is None:
            self._hold_folder()
        return save_run(self.checkpoint_state(), self.replay, path, self.logdir)

    def close(self) -> None:
        """Close the environments and the run logger, and give the run folder back."""
        if self._driver is not None:
            self._driver.close()
            self._driver = None
        self.eval_env.close()
        if self._logger is not None:
            self._logger.close()
            self._logger = None
        if self._run_lock is not None:
            self._run_lock.release()

    def __repr__(self) -> str:
        return (f"Finetuner(env={self.env_id!r}, variant={self.variant.name!r}, "
                f"env_steps={self.env_steps}, updates={self.updates})")


def _crossed(before: int, after: int, every: int) -> bool:
    """Whether a multiple of ``every`` lies in (before, after]."""
    return after // every > before // every
