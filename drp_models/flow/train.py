"""Training of the flow network on the simulators' exact flow (resumable, bounded in time).

Loss: RAFT's sequence loss (every update's estimate, weighted ``gamma^(n - 1 - i)``), the L1
error of (dx, dy) over the pixels where the exact flow is observable
(:func:`drp_models.flow.data.pair_validity`), averaged over all of them plus
``foreground_weight`` times its average over the robot's pixels (the tokens sit there).

Augmentation, drawn per pair: the two frames swapped (the exact flow back is the target), a
left-right flip, the background blanked outside the dilated masks as the environments'
``flow_on_foreground`` does (then only the kept pixels count), and photometric jitter (gain per
channel, brightness, a little noise).

A run folder holds ``checkpoint.pt`` (weights, optimizer, step, history; written every
``--save-every`` steps and at the end), ``loss.png`` and ``history.json``. Calling again with
the same folder resumes; ``--steps`` is the total planned (the learning-rate schedule spans it),
``--minutes`` bounds this call.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from drp_envs.atomic.extractor import blank_background
from drp_models.flow.data import PairSet
from drp_models.flow.net import FlowNetConfig, make_net


@dataclass(frozen=True)
class TrainConfig:
    """Optimization settings (the network's size is a :class:`FlowNetConfig`)."""

    steps: int = 9000
    batch_size: int = 8
    lr: float = 4e-4
    weight_decay: float = 1e-5
    warmup: int = 200
    gamma: float = 0.8
    foreground_weight: float = 1.0
    blank_probability: float = 0.5
    clip_grad: float = 1.0
    seed: int = 0


def augment(pairs: PairSet, index: np.ndarray, rng: np.random.Generator, blank_p: float) -> dict:
    """A training batch of ``index``: frames float32 [B, 2, 3, S, S] (0..255), flow [B, 2, S, S],
    weight masks ``valid`` and ``fg`` bool [B, S, S]."""
    frames, flows, valid, fg = [], [], [], []
    for i in index:
        d = int(rng.integers(2))  # 1: the pair backwards
        a, b = pairs.frames[i, d], pairs.frames[i, 1 - d]
        fa, fb = pairs.foreground[i, d], pairs.foreground[i, 1 - d]
        flow = pairs.flow[i, d].astype(np.float32)
        ok = pairs.valid[i, d].copy()
        if rng.random() < blank_p:
            a, b = blank_background(a, fa), blank_background(b, fb)
            ok &= a.any(-1) | fa  # blanked pixels show nothing to follow
        pair = np.stack([a, b]).astype(np.float32)
        gain = rng.uniform(0.8, 1.2, size=(1, 1, 1, 3)) * rng.uniform(0.85, 1.15)
        pair = pair * gain + rng.normal(0, 2.0, size=pair.shape)
        if rng.random() < 0.5:
            pair, flow = pair[:, :, ::-1], flow[:, ::-1] * np.float32([-1, 1])
            ok, fa = ok[:, ::-1], fa[:, ::-1]
        frames.append(np.clip(pair, 0, 255).transpose(0, 3, 1, 2))
        flows.append(flow.transpose(2, 0, 1))
        valid.append(ok)
        fg.append(fa & ok)
    as_tensor = lambda x: torch.from_numpy(np.ascontiguousarray(np.stack(x)))  # noqa: E731
    return {
        "frames": as_tensor(frames).float(),
        "flow": as_tensor(flows).float(),
        "valid": as_tensor(valid),
        "fg": as_tensor(fg),
    }


def sequence_loss(
    estimates: list[torch.Tensor], batch: dict, gamma: float, fg_weight: float
) -> torch.Tensor:
    """The weighted L1 sequence loss of the module docstring."""
    valid, fg = batch["valid"].float(), batch["fg"].float()
    n, total = len(estimates), 0.0
    for i, est in enumerate(estimates):
        err = (est - batch["flow"]).abs().sum(1)
        term = (err * valid).sum() / valid.sum().clamp(min=1)
        term = term + fg_weight * (err * fg).sum() / fg.sum().clamp(min=1)
        total = total + gamma ** (n - 1 - i) * term
    return total


@torch.no_grad()
def predict(net: torch.nn.Module, frames: np.ndarray, batch_size: int = 32) -> np.ndarray:
    """Flows float32 [N, S, S, 2] of uint8 pairs [N, 2, S, S, 3] (torch, for validation)."""
    net.eval()
    out = []
    for start in range(0, len(frames), batch_size):
        chunk = torch.from_numpy(frames[start : start + batch_size]).float()
        chunk = chunk.permute(0, 1, 4, 2, 3)
        out.append(net(chunk[:, 0], chunk[:, 1], every=False)[-1].permute(0, 2, 3, 1).numpy())
    return np.concatenate(out) if out else np.zeros((0,) + frames.shape[2:4] + (2,), np.float32)


def blanked(pairs: PairSet) -> np.ndarray:
    """The pairs' frames blanked outside their dilated masks (uint8 [N, 2, S, S, 3])."""
    out = pairs.frames.copy()
    for i in range(len(pairs)):
        for j in range(2):
            out[i, j] = blank_background(pairs.frames[i, j], pairs.foreground[i, j])
    return out


def foreground_epe(flow: np.ndarray, pairs: PairSet) -> dict[str, float]:
    """Median and mean end-point error of forward ``flow`` [N, S, S, 2] over the robot's pixels
    of the first frames, and zero flow's (all robot pixels, as the benchmark scores them)."""
    truth = pairs.flow[:, 0].astype(np.float32)
    fg = pairs.foreground[:, 0]
    err = np.linalg.norm(flow - truth, axis=-1)[fg]
    zero = np.linalg.norm(truth, axis=-1)[fg]
    return {
        "median": float(np.median(err)),
        "mean": float(err.mean()),
        "zero_median": float(np.median(zero)),
        "zero_mean": float(zero.mean()),
    }


def validate(net: torch.nn.Module, pairs: PairSet) -> dict[str, float]:
    """Foreground EPE of the network on raw and on blanked frames."""
    raw = foreground_epe(predict(net, pairs.frames), pairs)
    blank = foreground_epe(predict(net, blanked(pairs)), pairs)
    return {**{f"raw_{k}": v for k, v in raw.items()}, "blank_median": blank["median"],
            "blank_mean": blank["mean"]}


def _lr(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to 5% over ``cfg.steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    done = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * done)))


def plot_history(history: dict, path: Path) -> None:
    """Training loss (smoothed) and validation EPE against steps, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    steps, loss = np.array(history["step"]), np.array(history["loss"])
    if len(loss):
        k = max(1, len(loss) // 50)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        left.plot(steps[: len(smooth)] + k // 2, smooth)
    left.set(xlabel="step", ylabel="sequence loss", yscale="log", title="training loss")
    val = history["val"]
    if val:
        vs = [v["step"] for v in val]
        right.plot(vs, [v["raw_median"] for v in val], label="network, raw frames")
        right.plot(vs, [v["blank_median"] for v in val], label="network, blanked")
        right.plot(vs, [v["raw_zero_median"] for v in val], "k--", label="zero flow")
        right.legend()
    right.set(xlabel="step", ylabel="median EPE on robot pixels (px)",
              title="held-out bodies (validation)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def train(
    out_dir: str | Path,
    pairs: PairSet,
    val: PairSet | None,
    net_config: FlowNetConfig | None = None,
    config: TrainConfig | None = None,
    minutes: float | None = None,
    save_every: int = 250,
    val_every: int = 500,
    progress: bool = True,
) -> dict:
    """Train (or resume) the run in ``out_dir`` until ``config.steps`` or ``minutes``.

    Returns the history: ``step``/``loss`` lists, ``val`` (validation rows), ``seconds`` (wall
    time over all calls), ``net``/``train`` (the configurations).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    cfg = config or TrainConfig()
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=False)
        net_config = FlowNetConfig(**ckpt["history"]["net"])
        cfg = TrainConfig(**{**ckpt["history"]["train"], "steps": cfg.steps})
    net_config = net_config or FlowNetConfig()
    torch.manual_seed(cfg.seed)
    net = make_net(net_config)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history = {"step": [], "loss": [], "val": [], "seconds": 0.0,
               "net": net_config.to_dict(), "train": cfg.__dict__, "pairs": len(pairs)}
    step = 0
    rng = np.random.default_rng(cfg.seed)
    if ckpt_path.exists():
        net.load_state_dict(ckpt["net"])
        opt.load_state_dict(ckpt["opt"])
        history = {**ckpt["history"], "train": cfg.__dict__}
        step = ckpt["step"]
        rng.bit_generator.state = ckpt["rng"]

    def save() -> None:
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "step": step,
                    "rng": rng.bit_generator.state, "history": history}, tmp)
        tmp.replace(ckpt_path)
        (out / "history.json").write_text(json.dumps(history, indent=1))
        plot_history(history, out / "loss.png")

    def run_validation() -> None:
        if val is not None and len(val):
            row = {"step": step, **validate(net, val)}
            history["val"].append(row)
            if progress:
                tqdm.write(
                    f"step {step}: validation median EPE {row['raw_median']:.3f} px raw, "
                    f"{row['blank_median']:.3f} blanked (zero flow {row['raw_zero_median']:.3f})"
                )

    start = time.perf_counter()
    seconds0 = history["seconds"]
    deadline = None if minutes is None else start + 60 * minutes
    bar = tqdm(total=cfg.steps, initial=step, desc="flow-train", unit="step",
               disable=not progress)
    try:
        while step < cfg.steps and (deadline is None or time.perf_counter() < deadline):
            net.train()
            index = rng.integers(0, len(pairs), cfg.batch_size)
            batch = augment(pairs, index, rng, cfg.blank_probability)
            for group in opt.param_groups:
                group["lr"] = _lr(step, cfg)
            estimates = net(batch["frames"][:, 0], batch["frames"][:, 1])
            loss = sequence_loss(estimates, batch, cfg.gamma, cfg.foreground_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip_grad)
            opt.step()
            step += 1
            history["step"].append(step)
            history["loss"].append(loss.item())
            history["seconds"] = seconds0 + time.perf_counter() - start
            bar.update()
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}")
            if step % val_every == 0:
                run_validation()
            if step % save_every == 0:
                save()
    finally:
        bar.close()
        if not history["val"] or history["val"][-1]["step"] != step:
            run_validation()
        save()
    return history


def load_net(run_dir: str | Path) -> torch.nn.Module:
    """The network of a run folder's checkpoint, in eval mode."""
    ckpt = torch.load(Path(run_dir) / "checkpoint.pt", weights_only=False)
    net = make_net(FlowNetConfig(**ckpt["history"]["net"]))
    net.load_state_dict(ckpt["net"])
    return net.eval()
