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

Run folder (``logdir``): config.json, metrics.jsonl + TensorBoard
(drp_models.runtime.run_folder.RunLogger),
``videos/eval-<step>.mp4``, ``checkpoints/step-<step>.pt`` (models, optimizers, RNG states,
counters) beside ``checkpoints/replay-<step>.npz``. ``Finetuner.from_env`` on a logdir that
holds a checkpoint resumes it: same step counter, same replay; the interrupted episode is not
continued (a new one starts, marked is_first in the replay).

With ``num_envs > 1`` the steps are collected from ``gymnasium.make_vec(..., "async")``; a
vector step adds up to ``num_envs`` env steps, so ``train(steps)`` may end up to
``num_envs - 1`` steps past ``steps``. An env step is an action taken: the reset step of the
next-step autoreset is stored (is_first) but not counted. The async workers are started with
"spawn" (MuJoCo's EGL contexts hang in a forked child), so a script that trains with
``num_envs > 1`` needs the usual ``if __name__ == "__main__":`` guard.

The filter of line 7 starts when the prefill ends (the prefill needs no model); each env keeps
taking random actions until its next episode starts, and from that step on acts with the actor,
so that the filter never starts in the middle of an episode.
"""

from __future__ import annotations

import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

import drp_envs  # noqa: F401  (registers the DRP/* ids)
from agents.behavior import ActorCritic
from agents.config import FinetuneConfig
from agents.evaluation import run_episodes
from agents.memory import check_update_memory
from agents.persistence import (
    apply_resume_changes,
    read_run,
    restore_run,
    resume_changes,
    save_run,
)
from agents.replay import ReplayBuffer
from agents.run_checks import check_episode_lengths
from agents.variants import (
    Variant,
    check_observation_space,
    check_pretrained_config,
    get_variant,
    weights_to_load,
)
from agents.world_model import FilterState, WorldModel
from drp_envs.atomic import TokenSpec
from drp_models.pretrained import PretrainedInfo, load_pretrained, read_pretrained
from drp_models.runtime.checkpoint import latest_checkpoint
from drp_models.runtime.device import default_device, parse_device
from drp_models.runtime.run_lock import RunLock
from drp_models.runtime.stop_signals import stop_on_signals, stop_requested


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None,
             max_episode_steps: int | None = None) -> gym.Env:
    """``gym.make`` with clear errors for an unknown id or an unsupported keyword argument."""
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise ValueError(f"cannot make environment {env_id!r}: {err}") from err
    except TypeError as err:
        raise ValueError(
            f"environment {env_id!r} does not accept keyword arguments {sorted(kwargs)}: {err}"
        ) from err


class ActorPolicy:
    """Actor mode on one environment, with the recurrent filter state inside (``reset()``)."""

    def __init__(self, finetuner: Finetuner, sample: bool = False) -> None:
        self.ft, self.sample = finetuner, sample
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next observation is an episode start."""
        self.state = self.ft.world_model.initial_filter(1)
        self.prev_action = torch.zeros(1, self.ft.action_dim)
        self.first = True

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        batched = {k: np.asarray(v)[None] for k, v in obs.items()}
        action = self.ft._act(batched, self.state, self.prev_action,
                              torch.tensor([self.first]), sample=self.sample)
        self.prev_action = torch.as_tensor(action)
        self.first = False
        return action[0]


class Finetuner:
    """The fine-tuning run: env(s), world model, actor-critic, replay, logging, checkpoints.

    Build it with :meth:`from_env` (or :meth:`load`), then call :meth:`train` and
    :meth:`evaluate`.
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
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env_id, self.config, self.variant = env_id, config, variant
        self.seed, self.num_envs = int(seed), int(num_envs)
        self.logdir = Path(logdir) if logdir is not None else None
        self.device = torch.device(device) if device is not None else default_device()
        self.pretrained_source = pretrained_source
        self.token_spec: TokenSpec | None = None
        self.env_kwargs: dict[str, Any] = {}
        if pretrained_model is not None:  # the env extracts the tokens the DAE was trained on
            self.token_spec = TokenSpec.from_model(pretrained_model.config)
            if self.token_spec.image_size != config.image_size:
                raise ValueError(f"the config's image_size is {config.image_size}, the "
                                 f"pre-trained model reads {self.token_spec.image_size} x "
                                 f"{self.token_spec.image_size} frames")
            self.env_kwargs = self.token_spec.env_kwargs()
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
        space = self.eval_env.observation_space
        check_observation_space(variant, space, env_id)
        if pretrained_model is not None:
            info = getattr(pretrained_model, "pretrained_info", None)
            check_pretrained_config(variant, pretrained_model.config, pretrained_source or "",
                                    None if info is None else info.schedule)
            if variant.needs_atomic:
                self.token_spec.check_space(space, f"environment {env_id!r}")
        action_space = self.eval_env.action_space
        if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"{env_id!r} must have a 1-D Box action space, got {action_space}")
        if tuple(space.spaces["pixels"].shape) != (config.image_size, config.image_size, 3):
            raise ValueError(
                f"{env_id!r} emits pixels {tuple(space.spaces['pixels'].shape)}, the config "
                f"expects ({config.image_size}, {config.image_size}, 3) (field image_size)"
            )
        self.observation_space, self.action_space = space, action_space
        self.action_dim = int(action_space.shape[0])
        if pretrained_model is not None:
            pretrained_model.to(self.device).train()
        self.world_model = WorldModel(config, variant, self.action_dim, pretrained_model,
                                      device=self.device, seed=self.seed)
        self.behavior = ActorCritic(self.world_model.rssm.feature_dim, self.action_dim,
                                    config).to(self.device)
        self.replay = ReplayBuffer(config.replay_capacity, space, self.action_dim,
                                   seq_len=config.seq_len, seed=self.seed, num_envs=self.num_envs,
                                   context=self.world_model.context)
        self.env_steps = 0
        self.updates = 0
        self.episodes = 0
        self.warmed_up = False
        self._credit = 0  # env steps not yet paid for by an update (train_every)
        self._action_rng = np.random.default_rng(self.seed)
        self._venv: gym.vector.VectorEnv | None = None
        self._logger = None
        self._last_eval: dict[str, Any] | None = None
        self._without_replay = False  # loaded with with_replay=False: never save or train
        if config.memory_check:  # measured on one sequence, before any env step
            self.memory_estimate = check_update_memory(self)

    # ---------------------------------------------------------------------------- building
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
        **overrides: Any,
    ) -> Finetuner:
        """Build a run for ``env_id``; resume it if ``logdir`` holds a checkpoint.

        Every check (unknown variant or device, env without the observations the variant reads,
        a pre-trained folder that is not a DRP checkpoint or does not match the variant, episode
        lengths beyond the task's) raises ``ValueError`` here, before any training.
        ``overrides`` are FinetuneConfig fields (strings are converted). ``variant``,
        ``preset``, ``seed`` and ``num_envs`` default to "drp", "small", 0 and 1 for a new run.

        A resumed run keeps its stored settings: the arguments given (those left as None are
        not compared) must agree with them, else `agents.persistence.ResumeMismatchError` lists
        the differences; logging/evaluation/checkpoint intervals are applied and recorded.
        ``logdir`` is locked for this process until :meth:`close` (`drp_models.runtime.run_lock`).
        """
        v = get_variant("drp" if variant is None else variant)
        config = FinetuneConfig.for_env(env_id, preset or "small", **overrides)
        device = parse_device(device)
        lock = RunLock(logdir) if logdir is not None else None
        try:
            if logdir is not None and latest_checkpoint(logdir) is not None:
                ft = cls.load(logdir, device=device)
                try:
                    if ft.env_id != env_id or variant is not None and ft.variant.name != v.name:
                        raise ValueError(
                            f"{logdir} holds a run of {ft.env_id!r} / variant "
                            f"{ft.variant.name!r}, not {env_id!r} / {v.name!r}: use another "
                            "logdir"
                        )
                    apply_resume_changes(ft, resume_changes(ft, pretrained, preset, seed,
                                                            num_envs, overrides))
                except BaseException:
                    ft.close()
                    raise
                lock.release()  # ft holds the folder through its own lock (taken by load)
                return ft
            check_episode_lengths(config, env_id)
            model, source = None, None
            if v.pretrained:
                info = read_weights(weights_to_load(v, pretrained))
                model, source = load_weights(info, device), info.source
            elif v.random_init:  # no-pre: the DRP stack of the model preset, random weights
                from drp_models.config import get_preset, preset_names
                from drp_models.model import DRPModel

                torch.manual_seed(0 if seed is None else seed)
                model = DRPModel(get_preset(preset if preset in preset_names() else "small"))
                if pretrained is not None:
                    warnings.warn(f"variant {v.name!r} starts from random weights; ignoring "
                                  f"{pretrained}", stacklevel=2)
            elif pretrained is not None:
                warnings.warn(f"variant {v.name!r} uses no pre-trained model; ignoring "
                              f"{pretrained}", stacklevel=2)
            ft = cls(env_id, config, v, model, seed=0 if seed is None else seed, logdir=logdir,
                     num_envs=1 if num_envs is None else num_envs, device=device,
                     pretrained_source=source)
        except BaseException:
            if lock is not None:
                lock.release()
            raise
        ft._run_lock, ft.resume_changes = lock, []
        return ft

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = None,
             with_replay: bool = True) -> Finetuner:
        """Rebuild a run from a checkpoint file or from a logdir (its newest good checkpoint:
        a damaged one is set aside with a warning, see `agents.persistence.read_run`).

        With its replay (to train on) the run folder is locked for this process until
        :meth:`close`. ``with_replay=False`` skips reading the replay file (enough to evaluate
        the policy; the replay stays empty, so do not resume training from such an instance),
        takes no lock and changes nothing in the folder."""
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

        SIGINT / SIGTERM end the loop after the current step; the run saves its checkpoint and
        `drp_models.runtime.stop_signals.RunInterrupted` is raised."""
        cfg = self.config
        if self._without_replay:
            raise ValueError("this Finetuner was loaded with with_replay=False: it cannot train")
        self._open_logger()
        venv, obs = self._collector()
        start_steps, start_time = self.env_steps, time.time()
        sums: dict[str, float] = defaultdict(float)
        count = 0
        bar = tqdm(total=steps, initial=min(self.env_steps, steps), disable=not progress,
                   desc=f"finetune {self.env_id} [{self.variant.name}]", unit="step")
        while self.env_steps < steps and stop_requested() is None:
            # random exploration (Table 5) during the prefill, and after it in each env until its
            # next episode starts: the filter (line 7) starts at an episode start, never mid-way
            action = self._action_rng.uniform(self.action_space.low, self.action_space.high,
                                              (self.num_envs, self.action_dim))
            action = action.astype(np.float32)
            if self.env_steps >= cfg.prefill:
                if self._filter is None:
                    self._filter = self.world_model.initial_filter(self.num_envs)
                self._on_policy |= self._first
                # lines 7-8: posterior z_t, s_t and a_t ~ pi(a_t | s_t)
                policy = self._act(obs, self._filter, torch.as_tensor(self._prev_action),
                                   torch.as_tensor(self._first), sample=True)
                action = np.where(self._on_policy[:, None], policy, action).astype(np.float32)
            before = self.env_steps
            obs, n = self._env_step(venv, action)  # line 9 (adds every env's step to the replay)
            bar.update(n)
            self._credit += n
            if self.env_steps >= cfg.prefill and self.replay.num_sequences() > 0:
                todo = 0
                if not self.warmed_up:
                    todo, self.warmed_up, self._credit = cfg.warmup_updates, True, 0
                todo += self._credit // cfg.train_every
                self._credit %= cfg.train_every
                for _ in range(todo):  # lines 10-23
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

    # -------------------------------------------------------------------------- collection
    def _collector(self) -> tuple[gym.vector.VectorEnv, dict[str, np.ndarray]]:
        if self._venv is None:
            kwargs = dict(self.env_kwargs)
            if self.config.episode_steps is not None:
                kwargs["max_episode_steps"] = self.config.episode_steps
            if self.num_envs > 1:  # spawn: MuJoCo's GL contexts do not survive a fork
                self._venv = gym.make_vec(self.env_id, num_envs=self.num_envs,
                                          vectorization_mode="async",
                                          vector_kwargs={"context": "spawn"}, **kwargs)
            else:
                self._venv = gym.make_vec(self.env_id, num_envs=1, vectorization_mode="sync",
                                          **kwargs)
            # a fresh run starts from ``seed``; a resumed one from a seed of its episode count
            obs, _ = self._venv.reset(seed=self.seed + 10007 * self.episodes)
            self._obs = obs
            self._done = np.zeros(self.num_envs, bool)
            self._ep_return = np.zeros(self.num_envs)
            self._ep_success = np.zeros(self.num_envs, bool)
            self._prev_action = np.zeros((self.num_envs, self.action_dim), np.float32)
            self._first = np.ones(self.num_envs, bool)
            self._on_policy = np.zeros(self.num_envs, bool)  # env acts with the actor
            self._filter = None
            zeros = np.zeros(self.action_dim, np.float32)
            for i in range(self.num_envs):
                self.replay.add(_index(obs, i), zeros, 0.0, True, False, env_index=i)
        return self._venv, self._obs

    def _env_step(self, venv: gym.vector.VectorEnv, action: np.ndarray
                  ) -> tuple[dict[str, np.ndarray], int]:
        """Step every env; store o_t, a_{t-1}, r_t. Next-step autoreset: after an episode ends
        the following vector step returns the reset observation (its action is ignored, it does
        not count as an env step). Returns the observations and the env steps taken."""
        obs, reward, terminated, truncated, info = venv.step(action)
        first = self._done.copy()
        zeros = np.zeros(self.action_dim, np.float32)
        for i in range(self.num_envs):
            if first[i]:
                self.replay.add(_index(obs, i), zeros, 0.0, True, False, env_index=i)
                continue
            self.replay.add(_index(obs, i), action[i], float(reward[i]), False,
                            bool(terminated[i]), env_index=i)
            self._ep_return[i] += float(reward[i])
            if "success" in info and info.get("_success", np.ones(self.num_envs, bool))[i]:
                self._ep_success[i] |= float(info["success"][i]) >= 1.0
        taken = int((~first).sum())
        self.env_steps += taken
        done = np.logical_and(np.logical_or(terminated, truncated), ~first)
        for i in np.flatnonzero(done):
            self.episodes += 1
            metrics = {"train/return": float(self._ep_return[i])}
            if "success" in info:
                metrics["train/success"] = float(self._ep_success[i])
            self._log(metrics)
            self._ep_return[i], self._ep_success[i] = 0.0, False
        self._done = done
        self._prev_action = np.where(first[:, None], 0.0, action).astype(np.float32)
        self._first = first
        self._obs = obs
        return obs, taken

    @torch.no_grad()
    def _act(self, obs: dict[str, np.ndarray], state: FilterState, prev_action: torch.Tensor,
             is_first: torch.Tensor, sample: bool) -> np.ndarray:
        """Filter one step (line 7) in place of ``state`` and pick the action (line 8)."""
        new = self.world_model.filter_step(state, obs, prev_action, is_first)
        state.z, state.s = new.z, new.s
        feat = self.world_model.rssm.feature(new.s)
        actor = self.behavior.actor
        action = actor(feat).sample() if sample else actor.mode(feat)
        return action.float().cpu().numpy()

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
        return save_run(self, path)

    def close(self) -> None:
        """Close the environments and the run logger."""
        if self._venv is not None:
            self._venv.close()
            self._venv = None
        self.eval_env.close()
        if self._logger is not None:
            self._logger.close()
            self._logger = None
        if getattr(self, "_run_lock", None) is not None:
            self._run_lock.release()

    def __repr__(self) -> str:
        return (f"Finetuner(env={self.env_id!r}, variant={self.variant.name!r}, "
                f"env_steps={self.env_steps}, updates={self.updates})")


def read_weights(pretrained: str | Path | PretrainedInfo) -> PretrainedInfo:
    """The config of pre-trained weights (read once), with a clear error when ``pretrained`` is
    not a DRP pre-trained folder or name."""
    try:
        return read_pretrained(pretrained)
    except (FileNotFoundError, TypeError, KeyError) as err:
        raise ValueError(f"{pretrained} is not a DRP pre-trained checkpoint: {err}") from err
    except ValueError as err:
        raise ValueError(f"{pretrained} is not a usable DRP pre-trained checkpoint: {err}"
                         ) from err


def load_weights(info: PretrainedInfo, device: torch.device | str | None = None
                 ) -> torch.nn.Module:
    """The DRP bundle of ``info`` on ``device`` (its ``pretrained_info`` set)."""
    try:
        return load_pretrained(info, component="all", device=device or default_device())
    except (FileNotFoundError, OSError, RuntimeError) as err:
        raise ValueError(f"{info.source} is not a DRP pre-trained checkpoint: {err}") from err


def _crossed(before: int, after: int, every: int) -> bool:
    """Whether a multiple of ``every`` lies in (before, after]."""
    return after // every > before // every


def _index(obs: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: v[i] for k, v in obs.items()}
