"""What a finished pre-training run writes beside its weights: the loss curves and the model
card."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drp_models.config import config_to_dict, get_preset
from drp_models.pretrain_config import PretrainConfig
from drp_models.pretrained import config_differences
from drp_models.runtime.figures import pyplot
from drp_models.runtime.run_folder import read_metrics


def plot_losses(logdir: str | Path, out: str | Path | None = None) -> Path | None:
    """Plot every logged metric whose name contains "loss" to ``logdir/losses.png``, written
    atomically (a full disk or an unwritable folder is a one-line ``FileWriteError``)."""
    plt = pyplot()

    from drp_models.runtime.atomic_write import atomic_write

    entries = read_metrics(logdir)
    first = ("pretrain/mae_loss", "pretrain/dyn_loss")  # L_MAE (Eq. 5), L_dyn (Eq. 6) on top
    names = sorted({k for e in entries for k in e if "loss" in k},
                   key=lambda k: (first.index(k) if k in first else len(first), k))
    out = Path(out) if out is not None else Path(logdir) / "losses.png"
    fig, axes = plt.subplots(len(names) or 1, 1, figsize=(7, 2.4 * max(len(names), 1)),
                             squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=False):
        points = [(e["step"], e[name]) for e in entries if e.get(name) is not None]
        if points:
            ax.plot(*zip(*points, strict=True), lw=1.2)
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(f"DRP pre-training: {Path(logdir).name}", fontsize=10)
    fig.tight_layout()
    try:
        with atomic_write(out) as f:  # the format follows the suffix, as savefig(out) chose it
            fig.savefig(f, format=out.suffix.lstrip(".").lower() or "png", dpi=100)
    finally:
        plt.close(fig)
    return out


def model_card(cfg: PretrainConfig, step: int, atomic: Any) -> str:
    """The model_card.md of weights pre-trained by ``cfg`` for ``step`` steps; the model fields
    that differ from the preset (ablations, ``--set``) are listed."""
    changed = config_differences(config_to_dict(get_preset(cfg.preset)),
                                 config_to_dict(cfg.model_config()))
    changes = "; ".join(d.replace(" != ", " -> ") for d in changed) or "none"
    return (
        "# DRP pre-trained model\n\n"
        "Dual-Attention Encoder (+ MAE decoder) and latent dynamics model (RSSM, conv image\n"
        "encoder/decoder), pre-trained by Algorithm 1 of DRP (CVPR 2026).\n\n"
        f"- preset: {cfg.preset} (model config: config.json)\n"
        f"- changed from the preset: {changes}\n"
        f"- data: {cfg.data}\n"
        f"- steps: {step} (schedule {cfg.schedule}), batch {cfg.batch_size} x T={cfg.seq_len}\n"
        f"- atomic actions: {atomic}\n\n"
        "Load with `drp_models.load_pretrained(<this folder>)`.\n"
    )
