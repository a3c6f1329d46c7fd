"""What does pre-training give a target task? Zero-shot probes and world-model transfer.

Two instruments, both on fixed data (``benchmarks/transfer_data.py``: seeded episodes of every
DRP env with the simulator's state at every step, split into fitting and held-out episodes), so
that they measure the representation and the world model without the variance of RL:

``probe``  (no training) For each model -- every bundle given, and the same architecture at
           random init (several init seeds) -- the pre-trained latent dynamics model filters
           each episode (posterior, driven by its own a^agg under fine-tuning's block rule); its
           latent state z_t (deter + the posterior's class probabilities) and a^agg are probed
           by ridge regression (strength chosen by cross-validation over the fitting episodes)
           for the simulator's state: DMC joint positions without the root's x and joint
           velocities; Meta-World the hand, gripper and object positions and their velocities.
           Reported: held-out R^2 per env and target group, averaged over the scored columns.

``world-model``  The fine-tuning world model (Eq. 7-9; actor and critic off) of each run spec
           (a variant, optionally other weights or config fields) trained on the fitting
           episodes through the fine-tuning replay for N updates, evaluated on the held-out
           episodes every N/10 updates: image NLL (less its Gaussian constant), reward squared
           error (the reward head against the env's reward), and open-loop prediction error
           (the same image NLL) at horizons 1, 5 and 15 from the ASDM's prior given the true
           actions, started from its posterior every 5 steps.

Run::

    MUJOCO_GL=egl python benchmarks/transfer.py probe
    MUJOCO_GL=egl python benchmarks/transfer.py probe --models drp-small-sim,ipv-small-sim \\
        --envs DRP/WalkerRun-v0 --random-seeds 3
    MUJOCO_GL=egl python benchmarks/transfer.py world-model --envs DRP/WalkerRun-v0 \\
        --runs drp no-pre scratch ipv apv --seeds 0 1 2 --updates 300
    MUJOCO_GL=egl python benchmarks/transfer.py probe --quick   # seconds: the test's form
    MUJOCO_GL=egl python benchmarks/transfer.py control   # the in-domain positive control

``control`` pre-trains a diagnostic bundle on videos of the target bodies themselves (from
episodes of their own seeds) with the shipped ``drp-small-sim`` recipe: a yardstick that cannot
rank it above random init measures nothing. It is never shipped or reported as DRP.

A run spec of ``world-model`` is ``[label=]variant[@weights][+field=value...]``, e.g.
``drp-dec=drp+decoder_init=pretrained`` or ``in-domain=drp@runs/pretrain-in-domain/pretrained``.
Results go to ``runs/transfer/`` (JSON, markdown tables and PNG curves), each with the command
line that made it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from agents.model.aggregation import episode_blocks  # noqa: E402
from benchmarks.probing import probe  # noqa: E402
from benchmarks.transfer_data import DEFAULT_DIR, DataSpec, load, split  # noqa: E402
from drp_envs.atomic import ATOMIC_KEYS  # noqa: E402
from drp_envs.registration import ENV_IDS  # noqa: E402
from drp_models.runtime.figures import pyplot  # noqa: E402

AGG_WINDOW = 25  # FinetuneConfig.agg_window: a^agg reads blocks of 25 steps, as in fine-tuning
GROUPS = ("positions", "velocities")
HORIZONS = (1, 5, 15)
OPEN_LOOP_EVERY = 5  # open-loop rollouts start at every 5th step of a held-out episode
DEFAULT_MODELS = ("drp-small-sim", "ipv-small-sim", "apv-small-sim")
DEFAULT_RUNS = ("drp", "no-pre", "scratch", "ipv", "apv")
OUT = ROOT / "runs" / "transfer"


def command_line() -> str:
    return "MUJOCO_GL=egl python " + shlex.join(["benchmarks/transfer.py", *sys.argv[1:]])


# ------------------------------------------------------------------------------ the probes
def _tokens(data: dict[str, np.ndarray], rows: slice) -> dict[str, torch.Tensor]:
    batch = {k: torch.as_tensor(np.asarray(data[k][rows], np.float32)) for k in ATOMIC_KEYS}
    batch["atomic_mask"] = batch["atomic_mask"] > 0.5
    return batch


@torch.no_grad()
def latent_features(model: torch.nn.Module, data: dict[str, np.ndarray], chunk: int = 6,
                    seed: int = 0) -> dict[str, np.ndarray]:
    """{"z": [E, L, F], "agg": [E, L, d] (DAE models only)} of a dataset's episodes, reset rows
    dropped. z_t is the posterior's deterministic state beside its class probabilities (the
    sample's expectation); a^agg follows fine-tuning's block rule (blocks of 25 steps from the
    episode start)."""
    torch.manual_seed(seed)  # the posterior samples that feed the next step
    model = model.eval()
    device = next(model.parameters()).device
    episodes, length = data["pixels"].shape[:2]
    step = torch.arange(length).expand(1, length)
    zs, aggs = [], []
    for start in range(0, episodes, chunk):
        rows = slice(start, min(start + chunk, episodes))
        pixels = torch.as_tensor(data["pixels"][rows]).to(device)
        b = pixels.shape[0]
        first = (step == 0).expand(b, length)
        a_agg = None
        if model.config.action_source == "mat":
            positions, segments = episode_blocks(step.expand(b, length), first, AGG_WINDOW)
            tokens = {k: v.to(device) for k, v in _tokens(data, rows).items()}
            a_agg = model.mae.aggregate(tokens, positions.to(device), segments.to(device))
            aggs.append(a_agg[:, 1:].float().cpu().numpy())
        post, _ = model.dynamics.observe(pixels, a_agg, first.to(device))
        z = torch.cat([post.deter, post.logits.softmax(-1).flatten(-2)], -1)
        zs.append(z[:, 1:].float().cpu().numpy())
    out = {"z": np.concatenate(zs)}
    if aggs:
        out["agg"] = np.concatenate(aggs)
    return out


@torch.no_grad()
def zero_shot_dynamics(model: torch.nn.Module, data: dict[str, np.ndarray], seed: int = 0
                       ) -> dict[str, float]:
    """The pre-trained latent dynamics model itself on the held-out episodes, untrained on the
    task: its image NLL (less the Gaussian constant) on the posterior, the KL between posterior
    and prior per step, and its 5-step open-loop error (its prior rolled forward with its own
    a^agg from every 5th step), all per frame."""
    from drp_models.networks import preprocess
    from drp_models.rssm import categorical_kl

    torch.manual_seed(seed)
    model = model.eval()
    dyn = model.dynamics
    pixels = torch.as_tensor(data["pixels"])
    b, length = pixels.shape[:2]
    step = torch.arange(length).expand(b, length)
    first = step == 0
    a_agg = None
    if model.config.action_source == "mat":
        positions, segments = episode_blocks(step, first, AGG_WINDOW)
        a_agg = model.mae.aggregate(_tokens(data, slice(None)), positions, segments)
    post, prior = dyn.observe(pixels, a_agg, first)
    target = preprocess(pixels)

    def error(mean: torch.Tensor, frames: torch.Tensor) -> float:
        return float(0.5 * ((mean.float() - frames) ** 2).sum((-3, -2, -1)).mean())

    out = {"image_nll": error(dyn.decode(dyn.rssm.feature(post), pixels), target),
           "kl": float(categorical_kl(post.logits, prior.logits)[:, 1:].mean())}
    errors = []
    for t0 in range(1, length - 5, OPEN_LOOP_EVERY):
        state = post.index((slice(None), t0))
        for h in range(1, 6):
            state = dyn.rssm.img_step(state, None if a_agg is None else a_agg[:, t0 + h])
        pred = dyn.decode(dyn.rssm.feature(state).unsqueeze(1), pixels)[:, 0]
        errors.append(error(pred, target[:, t0 + 5]))
    out["open_loop_5"] = float(np.mean(errors))
    return out


def probe_scores(features: np.ndarray, data: dict[str, np.ndarray], spec: DataSpec
                 ) -> dict[str, float]:
    """Held-out R^2 (mean over scored columns) of a ridge probe from ``features`` [E, L, F] to
    each target group, fitted on the spec's fitting episodes."""
    fit_n = spec.fit_episodes
    e, length = features.shape[:2]
    groups = np.repeat(np.arange(fit_n), length)
    x_fit = features[:fit_n].reshape(fit_n * length, -1).astype(np.float64)
    x_test = features[fit_n:].reshape((e - fit_n) * length, -1).astype(np.float64)
    out = {}
    for group in GROUPS:
        y = data[group][:, 1:].astype(np.float64)
        r2, _ = probe(x_fit, y[:fit_n].reshape(fit_n * length, -1), groups, x_test,
                      y[fit_n:].reshape((e - fit_n) * length, -1))
        out[group] = float(np.nanmean(r2)) if np.isfinite(r2).any() else float("nan")
    out["mean"] = float(np.mean([out[g] for g in GROUPS]))
    return out


def _random_like(model_config: Any, seed: int) -> torch.nn.Module:
    from drp_models.model import DRPModel

    torch.manual_seed(seed)
    return DRPModel(model_config)


def config_digest(model_config: Any) -> str:
    """A short digest of a model config: equal configs give equal random-init networks."""
    text = json.dumps(asdict(model_config), sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def model_label(name: str) -> str:
    """A bundle's row label: a shipped name as is, a folder by its path."""
    return str(Path(name)) if Path(name).exists() else name


def run_probes(envs: list[str], models: list[str], random_seeds: list[int], spec_kw: dict,
               progress: bool = True, data_dir: str | Path = DEFAULT_DIR,
               out: Path | None = None) -> dict[str, Any]:
    """Probe scores {env: {model label: {feature: {group: R^2}}}} of every model on every env.
    Random-init rows are labelled ``random <bundle>`` and hold the mean over ``random_seeds``
    with each seed's score under ``seeds``. With ``out``, each (env, bundle) row and each (env,
    architecture) random-init row is stored under ``out/probe-runs/`` and read back by a later
    call with the same settings."""
    from drp_models import load_pretrained, read_pretrained
    from drp_models.runtime.atomic_write import write_text

    bundles = {name: read_pretrained(name) for name in models}
    results: dict[str, Any] = {}
    for env_id in envs:
        spec = DataSpec(env_id, **spec_kw)
        data = held = None
        done: dict[str, dict[str, Any]] = {}  # this env's rows by key, shared between bundles
        results[env_id] = {}
        for name, info in bundles.items():
            label = model_label(name)
            # The trained row is keyed by the bundle; the random-init rows by the architecture
            # alone, so that the snapshots of one run (and a re-trained bundle) share them.
            digest = config_digest(info.config)
            parts = {label: ({"bundle": str(info.folder)}, label,
                             lambda info=info: [load_pretrained(info, device="cpu")]),
                     f"random {label}": ({"config": digest, "random_seeds": list(random_seeds)},
                                         f"random-{digest}",
                                         lambda info=info: [_random_like(info.config, s)
                                                            for s in random_seeds])}
            for row, (identity, name_part, build) in parts.items():
                key = {"env": env_id, **identity, "data": spec_kw, "version": 3}
                memo = json.dumps(key, sort_keys=True)
                if memo in done:
                    results[env_id][row] = done[memo]
                    continue
                slug = f"{env_id.removeprefix('DRP/')}-{name_part}".replace("/", "_")
                path = None if out is None else out / "probe-runs" / f"{slug}.json"
                if path is not None and path.is_file():
                    stored = json.loads(path.read_text())
                    if stored.get("key") == key:
                        results[env_id][row] = done[memo] = stored["row"]
                        continue
                if data is None:
                    data = load(spec, data_dir, progress=progress)
                    _, held = split(data, spec)
                scores = [{**{k: probe_scores(v, data, spec)
                              for k, v in latent_features(net, data).items()},
                           "dynamics": zero_shot_dynamics(net, held)} for net in build()]
                mean = {k: {g: float(np.mean([s[k][g] for s in scores])) for g in scores[0][k]}
                        for k in scores[0]}
                entry: dict[str, Any] = {**mean}
                if len(scores) > 1:
                    entry["seeds"] = scores
                results[env_id][row] = done[memo] = entry
                if progress:
                    z = mean["z"]
                    print(f"{env_id:32s} {row:34s} z: pos {z['positions']:+.3f} vel "
                          f"{z['velocities']:+.3f}", flush=True)
                if path is not None:
                    write_text(path, json.dumps({"key": key, "row": entry}) + "\n")
    return results


def probe_table(results: dict[str, Any]) -> str:
    """Markdown: one row per env and model, R^2 of z_t and a^agg per target group."""
    lines = ["| env | model | z_t positions | z_t velocities | a^agg positions | "
             "a^agg velocities | zero-shot image NLL | KL | open-loop 5 |",
             "|---|---|---|---|---|---|---|---|---|"]

    def cell(entry: dict, feature: str, group: str) -> str:
        if feature not in entry:
            return "-"
        text = f"{entry[feature][group]:+.3f}"
        if "seeds" in entry:
            vals = [s[feature][group] for s in entry["seeds"]]
            text += f" ({min(vals):+.3f} .. {max(vals):+.3f})"
        return text

    for env_id, rows in results.items():
        for label, entry in rows.items():
            dyn = entry["dynamics"]
            lines.append(f"| {env_id} | {label} | " + " | ".join(
                cell(entry, f, g) for f in ("z", "agg") for g in GROUPS)
                + f" | {dyn['image_nll']:.1f} | {dyn['kl']:.2f} | {dyn['open_loop_5']:.1f} |")
    return "\n".join(lines)


def probe_verdict(results: dict[str, Any], model: str, margin: float = 0.05) -> str:
    """One line per bundle: on how many envs its z_t beats its random init by ``margin``
    (mean R^2 over the two groups)."""
    wins, envs = [], 0
    for env_id, rows in results.items():
        if model not in rows:
            continue
        envs += 1
        gap = rows[model]["z"]["mean"] - rows[f"random {model}"]["z"]["mean"]
        if gap >= margin:
            wins.append(env_id)
    return (f"{model}: z_t above random init by >= {margin} R^2 (mean of the groups) on "
            f"{len(wins)} of {envs} envs" + (f" ({', '.join(wins)})" if wins else ""))


def snapshot_bundles(run: str | Path) -> dict[str, int]:
    """``{bundle folder: pre-training step}`` of a ``drp pretrain`` run folder: every snapshot
    (``--snapshot-every``) and the final weights, in step order."""
    from drp_models import read_pretrained

    run = Path(run)
    folders = sorted((run / "snapshots").glob("step-*")) + [run / "pretrained"]
    steps = {}
    for folder in folders:
        if (folder / "config.json").is_file():
            extra = read_pretrained(folder).extra
            steps[str(folder)] = int((extra.get("taken_at") or {}).get("step", extra["steps"]))
    if not steps:
        raise ValueError(f"{run} holds no pre-trained weights (snapshots/step-*/ or "
                         "pretrained/): is it a drp pretrain run folder?")
    return dict(sorted(steps.items(), key=lambda item: item[1]))


def plot_probe_steps(results: dict[str, Any], steps: dict[str, int], out: Path) -> Path:
    """The z_t probe's gap over random init (mean of the groups) against pre-training steps,
    one line per env, from :func:`run_probes` results of the bundles in ``steps``."""
    from drp_models.runtime.figures import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for env_id, rows in results.items():
        points = [(step, rows[label]["z"]["mean"] - rows[f"random {label}"]["z"]["mean"])
                  for label, step in ((model_label(m), s) for m, s in steps.items())
                  if label in rows]
        ax.plot(*zip(*points, strict=True), marker="o", lw=1.2,
                label=env_id.removeprefix("DRP/").removesuffix("-v0"))
    ax.axhline(0.05, color="grey", ls="--", lw=1, label="target gap 0.05")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("pre-training step")
    ax.set_ylabel("z_t R^2, bundle - random init")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = out / "probe-steps.png"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------- world-model transfer
@dataclass(frozen=True)
class RunSpec:
    """One world-model start: ``[label=]variant[@weights][+field=value...]``."""

    label: str
    variant: str
    weights: str | None = None
    overrides: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, text: str) -> RunSpec:
        label, rest = "", text
        if "=" in text.split("+")[0]:
            label, _, rest = text.partition("=")
        head, *assignments = rest.split("+")
        variant, _, weights = head.partition("@")
        overrides = {}
        for item in assignments:
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise ValueError(f"run spec {text!r}: {item!r} is not field=value")
            overrides[key] = value
        from agents.model.variants import get_variant

        get_variant(variant)  # ValueError naming the valid variants
        return cls(label or rest, variant, weights or None, overrides)


def to_replay_rows(data: dict[str, np.ndarray], episode: int, t: int) -> dict[str, Any]:
    return {k: data[k][episode, t] for k in ("pixels", *ATOMIC_KEYS)}


def fill_replay(replay, data: dict[str, np.ndarray]) -> None:
    """Add every episode of ``data`` to a fine-tuning replay, step by step (row 0 the reset)."""
    for e in range(data["pixels"].shape[0]):
        for t in range(data["pixels"].shape[1]):
            obs = {k: np.asarray(data[k][e, t], np.float32) if k != "pixels"
                   else data[k][e, t] for k in ("pixels", *ATOMIC_KEYS)}
            replay.add(obs, data["action"][e, t], float(data["reward"][e, t]),
                       is_first=t == 0, is_terminal=False)


def held_out_batch(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The held-out episodes as one replay-like batch [E, L + 1, ...], the flow through the
    replay's int8 quantisation as training sees it."""
    from agents.run.replay import dequantize_flow, quantize_flow

    codes, scale = quantize_flow(data["atomic_flow"].astype(np.float32))
    batch = {k: data[k] for k in ("pixels", "atomic_coords", "action", "reward")}
    batch["atomic_flow"] = dequantize_flow(codes, scale).astype(np.float32)
    batch["atomic_mask"] = data["atomic_mask"] > 0.5
    e, length = data["pixels"].shape[:2]
    batch["is_first"] = np.zeros((e, length), bool)
    batch["is_first"][:, 0] = True
    batch["episode_step"] = np.tile(np.arange(length, dtype=np.int32), (e, 1))
    return batch


def _decode(wm, feat: torch.Tensor, context_pixels: torch.Tensor) -> torch.Tensor:
    if wm.context_encoder is None:
        return wm.decoder(feat)
    return wm.decoder(feat, wm.context_encoder(context_pixels))


@torch.no_grad()
def evaluate_world_model(wm, batch: dict[str, np.ndarray], seed: int = 0) -> dict[str, float]:
    """Held-out image NLL (less its constant), reward squared error and open-loop errors of a
    fine-tuning world model on whole episodes (context: the first frame)."""
    from drp_models.networks import image_nll

    torch.manual_seed(seed)
    was_training = wm.training
    wm.eval()
    try:
        full = wm.to_torch(batch)
        pixels, action, is_first = full["pixels"], full["action"], full["is_first"]
        const = 0.5 * math.log(2 * math.pi) * math.prod(pixels.shape[-3:])
        z_feat = image_embed = None
        if wm.pretrained is not None:
            dyn = wm.pretrained.dynamics
            image_embed = dyn.encoder(pixels)
            z_post, _ = dyn.observe(pixels, wm.aggregate(full), is_first, embed=image_embed)
            z_feat = dyn.rssm.feature(z_post)
        post, _ = wm.rssm.observe(wm.embed(pixels, z_feat, image_embed), action.float(),
                                  is_first)
        feat = wm.rssm.feature(post)
        first = pixels[:, 0]
        out = {"image_nll": float(image_nll(_decode(wm, feat, first), pixels)) - const,
               "reward_se": float(((wm.reward(feat).squeeze(-1).float()
                                    - full["reward"].float()) ** 2).mean())}
        length, longest = pixels.shape[1], max(HORIZONS)
        errors: dict[int, list[float]] = {h: [] for h in HORIZONS}
        for t0 in range(1, length - longest, OPEN_LOOP_EVERY):
            state = post.index((slice(None), t0))
            for h in range(1, longest + 1):
                state = wm.rssm.img_step(state, action[:, t0 + h].float())
                if h in errors:
                    pred = _decode(wm, wm.rssm.feature(state), first)
                    errors[h].append(float(image_nll(pred, pixels[:, t0 + h])) - const)
        out.update({f"open_loop_{h}": float(np.mean(v)) for h, v in errors.items()})
    finally:
        wm.train(was_training)
    return out


def train_world_model(env_id: str, run: RunSpec, seed: int, spec: DataSpec, updates: int,
                      evals: int = 10, preset: str = "small", progress: bool = True,
                      data_dir: str | Path = DEFAULT_DIR) -> dict[str, Any]:
    """Train ``run``'s fine-tuning world model on the fitting episodes of ``spec`` for
    ``updates`` updates (actor and critic off); the held-out metrics at 0 and every
    ``updates / evals`` updates."""
    from agents import Finetuner

    data = load(spec, data_dir, progress=progress)
    fit, held = split(data, spec)
    ft = Finetuner.from_env(env_id, pretrained=run.weights, variant=run.variant,
                            preset=preset, seed=seed, **run.overrides)
    try:
        for key, space in ft.observation_space.spaces.items():
            if tuple(space.shape) != data[key].shape[2:]:
                raise ValueError(f"{run.label}: the model reads {key} of shape {space.shape}; "
                                 f"the fixed data holds the env's default tokens "
                                 f"{data[key].shape[2:]}")
        fill_replay(ft.replay, fit)
        batch = held_out_batch(held)
        wm, cfg = ft.world_model, ft.config
        every = max(1, updates // evals)
        curve = [{"update": 0, **evaluate_world_model(wm, batch, seed)}]
        start = time.perf_counter()
        for u in range(1, updates + 1):
            wm.train_step(ft.replay.sample(cfg.batch_size), ft.replay.context)
            if u % every == 0 or u == updates:
                curve.append({"update": u, **evaluate_world_model(wm, batch, seed)})
                if progress:
                    last = curve[-1]
                    print(f"  {env_id} {run.label} seed {seed} update {u}: image "
                          f"{last['image_nll']:.1f} reward {last['reward_se']:.4f} open-loop-5 "
                          f"{last['open_loop_5']:.1f}", flush=True)
        seconds = time.perf_counter() - start
    finally:
        ft.close()
    return {"env": env_id, "run": run.label, "seed": seed, "updates": updates,
            "seconds": round(seconds, 1), "curve": curve}


def cached_world_model(out: Path, env_id: str, run: RunSpec, seed: int, spec: DataSpec,
                       updates: int, evals: int, preset: str, progress: bool,
                       data_dir: str | Path) -> dict[str, Any]:
    """:func:`train_world_model`, its result stored under ``out/runs/`` and read back by a
    later call with the same settings (an interrupted benchmark resumes run by run)."""
    from drp_models.runtime.atomic_write import write_text

    key = {"env": env_id, "run": asdict(run), "seed": seed, "data": asdict(spec),
           "updates": updates, "evals": evals, "preset": preset}
    slug = f"{env_id.removeprefix('DRP/')}-{run.label}-seed{seed}".replace("/", "_")
    path = out / "runs" / f"{slug}.json"
    if path.is_file():
        stored = json.loads(path.read_text())
        if stored.get("key") == key:
            if progress:
                print(f"  stored: {env_id} {run.label} seed {seed}", flush=True)
            return stored["result"]
    result = train_world_model(env_id, run, seed, spec, updates, evals, preset, progress,
                               data_dir)
    write_text(path, json.dumps({"key": key, "result": result}) + "\n")
    return result


WM_METRICS = ("image_nll", "reward_se", "open_loop_1", "open_loop_5", "open_loop_15")


def world_model_table(results: list[dict[str, Any]]) -> str:
    """Markdown: per env and run, each metric at the last update, mean +- std over seeds."""
    lines = ["| env | run | seeds | " + " | ".join(WM_METRICS) + " |",
             "|---|---|---|" + "---|" * len(WM_METRICS)]
    keys = sorted({(r["env"], r["run"]) for r in results}, key=lambda k: k[0])
    order = list(dict.fromkeys(r["run"] for r in results))
    keys.sort(key=lambda k: (k[0], order.index(k[1])))
    for env_id, label in keys:
        rows = [r for r in results if r["env"] == env_id and r["run"] == label]
        cells = []
        for m in WM_METRICS:
            vals = np.array([r["curve"][-1][m] for r in rows])
            digits = 4 if m == "reward_se" else 1
            cells.append(f"{vals.mean():.{digits}f} +- {vals.std():.{digits}f}")
        lines.append(f"| {env_id} | {label} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_world_model(results: list[dict[str, Any]], out: Path) -> Path:
    """Curves of image NLL and 5-step open-loop error over updates: mean and min-max over
    seeds, one panel row per env."""
    plt = pyplot()

    envs = list(dict.fromkeys(r["env"] for r in results))
    runs = list(dict.fromkeys(r["run"] for r in results))
    metrics = ("image_nll", "open_loop_5", "reward_se")
    fig, axes = plt.subplots(len(envs), len(metrics), figsize=(4.2 * len(metrics),
                                                                3.2 * len(envs)), squeeze=False)
    for i, env_id in enumerate(envs):
        for j, m in enumerate(metrics):
            ax = axes[i][j]
            for label in runs:
                rows = [r for r in results if r["env"] == env_id and r["run"] == label]
                if not rows:
                    continue
                x = np.array([p["update"] for p in rows[0]["curve"]])
                y = np.array([[p[m] for p in r["curve"]] for r in rows])
                ax.plot(x, y.mean(0), label=label)
                ax.fill_between(x, y.min(0), y.max(0), alpha=0.2)
            ax.set_title(f"{env_id.removeprefix('DRP/')}: {m}", fontsize=9)
            ax.set_xlabel("world-model updates")
            if m != "reward_se":
                ax.set_yscale("log")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# ------------------------------------------------------------------------ the positive control
# the recipe of the shipped drp-small-sim (its model card), float32 and every frame decoded
CONTROL_RECIPE = ("--preset", "small", "--no-cpu-bf16", "--decode-fraction", "1.0",
                  "--steps", "3000", "--batch-size", "16", "--schedule", "sequential",
                  "--deconstruct-fraction", "0.16667", "--save-every", "250",
                  "--log-every", "10", "--seed", "0")


def control_sources() -> tuple:
    """The evaluation targets themselves as corpus sources: walker run, hopper stand, cheetah
    run (visuals randomized as DMCR does) and the six Meta-World targets (stride 3)."""
    from drp_envs.registration import DMCR_TASKS, METAWORLD_TASKS
    from drp_envs.sim_corpus import Source

    dmc = tuple(Source(f"dmc-{d}-{t}", "dmc", t, d) for d, t in DMCR_TASKS.values())
    mw = tuple(Source(f"mw-{t.removesuffix('-v3')}", "metaworld", t, frame_stride=3)
               for t in METAWORLD_TASKS.values())
    return dmc + mw


def build_control(out: Path, videos_per_source: int = 16, frames: int = 60, seed: int = 100,
                  progress: bool = True) -> Path:
    """The positive control: a bundle pre-trained IN-DOMAIN (videos of the target bodies, from
    episodes of their own seeds, never the benchmark's) with the recipe of the shipped
    ``drp-small-sim``. Diagnostic only: never shipped or reported as DRP. Each stage resumes
    (the corpus skips finished videos, ``drp pretrain`` resumes its run folder)."""
    import subprocess

    from drp_models.data.sim_videos import render_corpus

    corpus, cache, run = out / "corpus", out / "cache", out / "pretrain"
    # every target body is trained on: the split holds out 10% of the episodes only
    render_corpus(corpus, videos_per_source=videos_per_source, frames=frames, seed=seed,
                  sources=control_sources(), progress=progress, allow_targets=True,
                  held_out_bodies=0)
    drp = [sys.executable, "-m", "agents.cli"]
    quiet = [] if progress else ["--quiet"]
    subprocess.run([*drp, "extract", "--data", str(corpus), "--out", str(cache), *quiet],
                   check=True, cwd=ROOT)
    subprocess.run([*drp, "pretrain", "--data", str(cache), "--logdir", str(run),
                    *CONTROL_RECIPE, *quiet], check=True, cwd=ROOT)
    return run / "pretrained"


# ------------------------------------------------------------------------------------ CLI
def _write(out: Path, name: str, payload: Any, table: str) -> None:
    from drp_models.runtime.atomic_write import write_text

    write_text(out / f"{name}.json", json.dumps(payload, indent=1) + "\n")
    write_text(out / f"{name}.md", f"`{command_line()}`\n\n{table}\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="part", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--envs", default=",".join(ENV_IDS), help="comma-separated DRP ids")
    common.add_argument("--episodes", type=int, default=30)
    common.add_argument("--fit-episodes", type=int, default=24)
    common.add_argument("--steps", type=int, default=100, help="agent steps per episode")
    common.add_argument("--data-seed", type=int, default=0)
    common.add_argument("--out", default=str(OUT), help="folder for the results")
    common.add_argument("--data-dir", default=str(DEFAULT_DIR), help="cache of the fixed data")
    common.add_argument("--quick", action="store_true",
                        help="seconds: 4 episodes of 40 steps, one env of each simulator")
    common.add_argument("--quiet", action="store_true", help="no progress lines")
    p = sub.add_parser("probe", parents=[common], help="zero-shot probes (no training)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS),
                   help="comma-separated bundles (shipped names or folders)")
    p.add_argument("--random-seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--run", default=None,
                   help="a drp pretrain run folder: probe each of its snapshots and its final "
                   "weights instead of --models, and plot the gap against pre-training steps")
    w = sub.add_parser("world-model", parents=[common], help="world-model transfer")
    w.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS),
                   help="run specs: [label=]variant[@weights][+field=value...]")
    w.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    w.add_argument("--updates", type=int, default=300)
    w.add_argument("--evals", type=int, default=10)
    w.add_argument("--preset", default="small")
    c = sub.add_parser("control", parents=[common],
                       help="build the in-domain positive-control bundle (about an hour here)")
    c.add_argument("--videos-per-source", type=int, default=16)
    args = parser.parse_args(argv)
    if args.part == "control":
        bundle = build_control(Path(args.out) / "control", args.videos_per_source,
                               progress=not args.quiet)
        print(f"positive-control bundle: {bundle}\n{command_line()}")
        return 0

    envs = [e for e in args.envs.split(",") if e]
    spec_kw = {"episodes": args.episodes, "fit_episodes": args.fit_episodes,
               "steps": args.steps, "seed": args.data_seed}
    if args.quick:
        envs = envs if args.envs != ",".join(ENV_IDS) else ["DRP/WalkerRun-v0", "DRP/Reach-v0"]
        spec_kw.update(episodes=4, fit_episodes=3, steps=40)
    try:
        for e in envs:
            DataSpec(e, **spec_kw)
    except ValueError as err:
        print(f"transfer.py: error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    start = time.perf_counter()
    if args.part == "probe":
        models = [m for m in args.models.split(",") if m]
        if args.run is not None:
            try:
                steps = snapshot_bundles(args.run)
            except ValueError as err:
                print(f"transfer.py: error: {err}", file=sys.stderr)
                return 2
            models = list(steps)
        results = run_probes(envs, models, args.random_seeds, spec_kw, not args.quiet,
                             args.data_dir, out)
        if args.run is not None:
            print(f"gap against pre-training steps: {plot_probe_steps(results, steps, out)}")
        labels = [model_label(m) for m in models]
        verdicts = [probe_verdict(results, label) for label in labels]
        table = probe_table(results) + "\n\n" + "\n".join(f"- {v}" for v in verdicts)
        _write(out, "probe", {"command": command_line(), "data": spec_kw, "results": results},
               table)
    else:
        if args.updates < 1 or args.evals < 1:
            print("transfer.py: error: --updates and --evals must be >= 1", file=sys.stderr)
            return 2
        if args.quick:
            args.updates, args.evals = min(args.updates, 2), min(args.evals, 2)
        try:
            runs = [RunSpec.parse(r) for r in args.runs]
        except ValueError as err:
            print(f"transfer.py: error: {err}", file=sys.stderr)
            return 2
        results = []
        for env_id in envs:
            spec = DataSpec(env_id, **spec_kw)
            for run in runs:
                for seed in args.seeds:
                    results.append(cached_world_model(
                        out, env_id, run, seed, spec, args.updates, args.evals, args.preset,
                        not args.quiet, args.data_dir))
        table = world_model_table(results)
        _write(out, "world_model", {"command": command_line(), "data": spec_kw,
                                    "results": results}, table)
        plot_world_model(results, out / "world_model.png")
    print(table)
    print(f"\n{time.perf_counter() - start:.0f} s; results in {out}\n{command_line()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
