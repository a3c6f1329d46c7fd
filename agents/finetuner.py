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

Lines 7-9 are the driver's (:mod:`agents.driver`: vector env, autoreset, episode statistics, the
prefill hand-off); :meth:`Finetuner.act` is lines 7-8 for a batch of envs. Building a run and
the checks it passes: :mod:`agents.run_setup` and :mod:`agents.run_checks`; checkpoints:
:mod:`agents.persistence`.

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
from agents.behavior import ActorCritic
from agents.config import FinetuneConfig
from agents.driver import Driver, make_env
from agents.evaluation import run_episodes
from agents.memory import check_update_memory
from agents.persistence import load_run, save_run
from agents.policy import ActorPolicy, ActorState
from agents.replay import ReplayBuffer
from agents.run_checks import check_env, check_run_arguments, token_spec_for
from agents.run_setup import start_run
from agents.variants import Variant
from agents.world_model import WorldModel
from drp_models.runtime.allocator import keep_freed_memory
from drp_models.runtime.device import default_device
from drp_models.runtime.inplace import inplace_activations
from drp_models.runtime.run_lock import RunLock, RunLockedError
from drp_models.runtime.stop_signals import stop_on_signals, stop_requested


class Finetuner:
    """The fine-tuning run: env(s), world model, actor-critic, replay, logging, checkpoints.

    Build it with :meth:`from_env` (or :meth:`load`), then call :meth:`train` and
    :meth:`evaluate`. Building checks the environment and the model against the variant
    (:func:`agents.run_checks.check_env`) and raises ``ValueError`` before any training.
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
        if config.keep_freed_memory:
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
            inplace_activations(module, config.inplace_activations)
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
        if config.memory_check:  # measured on one sequence, before any env step
            self.memory_estimate = check_update_memory(self)

    # a new run for an env and a variant, or the run a logdir holds, resumed: see start_run
    from_env = classmethod(start_run)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = None,
             with_replay: bool = True) -> Finetuner:
        """Rebuild a run from a checkpoint file or from a logdir (its newest good checkpoint:
        a damaged one is set aside with a warning, see `agents.persistence.read_run`).

        With its replay (to train on) the run folder is locked for this process until
        :meth:`close`. ``with_replay=False`` skips reading the replay file (enough to evaluate
        the policy; the replay stays empty, so do not resume training from such an instance),
        takes no lock and changes nothing in the folder. A folder that a live run of this
        process holds is refused (`drp_models.runtime.run_lock.RunLockedError`): close that
        run first, or resume through ``from_env(..., take_over=True)``."""
        ft = load_run(cls, path, device, with_replay)
        if ft._run_lock is not None:
            ft._run_lock.owner = f"a fine-tuning run of {ft.env_id}"
        return ft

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
                "resume_changes": list(getattr(self, "resume_changes", []))}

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
        """Run ``episodes`` episodes with the actor's mode (see agents.evaluation.run_episodes)."""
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
        return save_run(self, path)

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
