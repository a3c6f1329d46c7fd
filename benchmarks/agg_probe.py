"""What does the pre-trained a^agg carry about a task's actions? A linear probe on env rollouts.

DRP's premise is that a^agg, recomposed from the atomic actions of a few frames, stands for the
action that moved the scene. This script tests that on the fine-tuning environments themselves:
it rolls out uniform random actions, computes every step's a^agg with fine-tuning's block rule
(``agents.model.aggregation``: blocks of 25 steps from the episode start, positions from the block
start) and fits a ridge regression from a^agg at step t+1 (whose newest tokens are the flow
o_t -> o_{t+1}; column @0) or at step t+2 (@1: a body answers an action partly in the next
step, e.g. Meta-World's hand follows its mocap target with a lag) to the action a_t.
Reported: R^2 on held-out episodes, averaged over the action's dimensions, for

    pretrained   the DAE of the weights given (default: the shipped drp-small-sim)
    random DAE   the same architecture, randomly initialised (seed 0): what the token
                 pipeline and the architecture give without pre-training
    mean flow    a hand-made 5-number feature per step: mean and mean absolute flow of the
                 valid patches, and the share of valid slots (@1: two steps side by side)
    valid only   the share of valid slots alone (a floor for "the tokens say something moved")

An R^2 near 0 for every feature means the tokens themselves carry little about the action on
that task at 64 x 64, whatever the model; a pre-trained R^2 above the random DAE's means
pre-training made the action easier to read out. Each task is probed twice: with the
environment's estimated tokens and with ``atomic_source="simulator"`` (the exact flow of the
simulator, an upper bound on what any flow estimator could give at 64 x 64).

Run::

    MUJOCO_GL=egl python benchmarks/agg_probe.py
    MUJOCO_GL=egl python benchmarks/agg_probe.py --tasks DRP/Reach-v0 --episodes 20 \
        --pretrained runs/pretrain-small/pretrained
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import drp_envs  # noqa: E402,F401  (registers the DRP/* ids)
from agents.model.aggregation import episode_blocks  # noqa: E402
from benchmarks.probing import ridge_r2  # noqa: E402
from drp_envs.atomic import ATOMIC_KEYS  # noqa: E402
from drp_models import DRPModel, load_pretrained  # noqa: E402

AGG_WINDOW = 25
LAGS = (0, 1)  # a_t read from step t + 1 (its own motion) or t + 2 (one more frame of response)
STACKED = ("mean flow", "valid only")  # per-step features: stacked over the lag's frames


def rollout(env_id: str, episodes: int, episode_steps: int, seed: int,
            source: str = "estimated") -> list[dict]:
    """Uniform random episodes: per episode the tokens of every observation after a step and
    the action that led to it (``source``: the env's ``atomic_source``)."""
    env = gym.make(env_id, max_episode_steps=episode_steps, atomic_source=source)
    env.action_space.seed(seed)
    out = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        tokens = {k: [] for k in ATOMIC_KEYS}
        actions = []
        done = False
        while not done:
            action = env.action_space.sample()
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            for k in ATOMIC_KEYS:
                tokens[k].append(obs[k])
            actions.append(action)
        out.append({"tokens": {k: np.stack(v) for k, v in tokens.items()},
                    "actions": np.stack(actions).astype(np.float64)})
    env.close()
    return out


@torch.no_grad()
def agg_features(model: DRPModel, episode: dict) -> np.ndarray:
    """a^agg [T, dim] of one episode's steps under fine-tuning's block rule. The episode's first
    observation (the reset frame, no tokens) is not in ``episode``, so the block of step t
    holds the steps since the episode start, counted from 1: position = (t + 1) mod 25."""
    batch = {k: torch.as_tensor(v).unsqueeze(0) for k, v in episode["tokens"].items()}
    batch["atomic_mask"] = batch["atomic_mask"] > 0.5  # the model's mask is bool
    n = batch["atomic_mask"].shape[1]
    step = torch.arange(1, n + 1).unsqueeze(0)
    first = torch.zeros(1, n, dtype=torch.bool)
    positions, segments = episode_blocks(step, first, AGG_WINDOW)
    return model.mae.aggregate(batch, positions=positions, segments=segments)[0].double().numpy()


def flow_features(episode: dict) -> np.ndarray:
    flow = episode["tokens"]["atomic_flow"].astype(np.float64)  # [T, K, P, P, 2]
    mask = episode["tokens"]["atomic_mask"].astype(np.float64) > 0.5  # [T, K]
    per_slot = flow.mean(axis=(2, 3))  # [T, K, 2]
    abs_slot = np.abs(flow).mean(axis=(2, 3))
    n = np.maximum(mask.sum(1, keepdims=True), 1)
    mean = (per_slot * mask[..., None]).sum(1) / n
    mean_abs = (abs_slot * mask[..., None]).sum(1) / n
    share = mask.mean(1, keepdims=True)
    return np.concatenate([mean, mean_abs, share], axis=1)


def lagged(episodes: list[dict], features: dict[int, np.ndarray], lag: int,
           stack: bool) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (features of step t + 1 + lag, a_t) over episodes. Row i of an episode's features
    belongs to the observation after action i. ``stack``: the features of steps t + 1 .. t + 1
    + lag side by side (a per-step feature has no history of its own)."""
    xs, ys = [], []
    for ep in episodes:
        f, a = features[id(ep)], ep["actions"]
        n = len(a) - lag
        cols = range(lag + 1) if stack else [lag]
        xs.append(np.concatenate([f[c:c + n] for c in cols], axis=1))
        ys.append(a[:n])
    return np.concatenate(xs), np.concatenate(ys)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="DRP/Reach-v0,DRP/WalkerRun-v0",
                        help="comma-separated env ids")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per task")
    parser.add_argument("--episode-steps", type=int, default=150)
    parser.add_argument("--pretrained", default="drp-small-sim")
    parser.add_argument("--alpha", type=float, default=10.0, help="ridge penalty")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sources", default="estimated,simulator",
                        help="atomic_source values to probe: the estimated tokens (the default "
                             "env) and the simulator's exact flow (an upper bound)")
    args = parser.parse_args(argv)
    if args.episodes < 4:
        parser.error("--episodes must be >= 4 (a quarter of them are held out)")
    torch.set_num_threads(1)
    pretrained = load_pretrained(args.pretrained).eval()
    torch.manual_seed(0)
    random_model = DRPModel(pretrained.config).eval()
    rows = []
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    sources = [s.strip() for s in args.sources.split(",") if s.strip()]
    for task, source in [(t, s) for t in tasks for s in sources]:
        start = time.time()
        episodes = rollout(task, args.episodes, args.episode_steps, args.seed, source)
        held = max(1, args.episodes // 4)
        train, test = episodes[:-held], episodes[-held:]
        flows = {id(ep): flow_features(ep) for ep in episodes}
        features = {
            "pretrained": lambda ep: agg_features(pretrained, ep),
            "random DAE": lambda ep: agg_features(random_model, ep),
            "mean flow": lambda ep, flows=flows: flows[id(ep)],
            "valid only": lambda ep, flows=flows: flows[id(ep)][:, 4:5],  # the valid share alone
        }
        moved = np.concatenate([np.abs(ep["tokens"]["atomic_flow"]).mean(axis=(1, 2, 3, 4))
                                for ep in episodes])
        result = {"task": task, "source": source,
                  "steps": int(sum(len(ep["actions"]) for ep in episodes)),
                  "mean |flow| px": float(moved.mean())}
        for name, fn in features.items():
            x = {id(ep): fn(ep) for ep in episodes}
            for lag in LAGS:
                x_train, y_train = lagged(train, x, lag, stack=name in STACKED)
                x_test, y_test = lagged(test, x, lag, stack=name in STACKED)
                result[f"{name} @{lag}"] = ridge_r2(x_train, y_train, x_test, y_test,
                                                    args.alpha)
        result["seconds"] = time.time() - start
        rows.append(result)
        print(f"  {task} ({source} tokens): done in {result['seconds']:.0f} s", flush=True)

    names = [f"{n} @{lag}" for n in ("pretrained", "random DAE", "mean flow", "valid only")
             for lag in LAGS]
    print(f"\nheld-out R^2 of the action a_t from features of step t+1+lag (@lag; ridge, alpha "
          f"{args.alpha}; {args.episodes} random-action episodes of {args.episode_steps} steps "
          f"per task, the last {max(1, args.episodes // 4)} held out); weights: {args.pretrained}")
    print("| task | tokens | steps | mean abs flow (px) | " + " | ".join(names) + " |")
    print("|---|---|---|---|" + "---|" * len(names))
    for r in rows:
        print(f"| {r['task']} | {r['source']} | {r['steps']} | {r['mean |flow| px']:.3f} | "
              + " | ".join(f"{r[n]:.3f}" for n in names) + " |")
    print("\ncommand: python " + shlex.join(["benchmarks/agg_probe.py",
                                             *(argv if argv is not None else sys.argv[1:])]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
