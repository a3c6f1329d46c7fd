"""What a finished pre-training run writes beside its weights: the loss curves and the model
card."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from drp_models.config import config_to_dict, get_preset
from drp_models.pretrain_config import PretrainConfig
from drp_models.pretrain_validation import VALIDATION_METRICS, VALIDATION_PARTS
from drp_models.pretrained import config_differences
from drp_models.runtime.figures import pyplot
from drp_models.runtime.run_folder import read_metrics


def plot_losses(logdir: str | Path, out: str | Path | None = None) -> Path | None:
    """Plot every logged loss to ``logdir/losses.png``, written atomically (a full disk or an
    unwritable folder is a one-line ``FileWriteError``): each training metric whose name
    contains "loss" on its own axes, with the validation passes of the same quantity
    (``validation/<part>/<name>``, drp_models.pretrain_validation) beside it as marked lines,
    and the validation-only quantities (the image error, the KL) on axes of their own."""
    plt = pyplot()

    from drp_models.runtime.atomic_write import atomic_write

    entries = read_metrics(logdir)
    first = ("mae_loss", "dyn_loss")  # L_MAE (Eq. 5), L_dyn (Eq. 6) on top
    trained = {k.removeprefix("pretrain/") for e in entries for k in e
               if k.startswith("pretrain/") and "loss" in k}
    validated = {k.split("/")[-1] for e in entries for k in e if k.startswith("validation/")}
    names = sorted(trained | (validated & {"image_error", "kl"}),
                   key=lambda k: (first.index(k) if k in first else len(first), k))
    parts = sorted({k.split("/")[1] for e in entries for k in e if k.startswith("validation/")})
    out = Path(out) if out is not None else Path(logdir) / "losses.png"
    fig, axes = plt.subplots(len(names) or 1, 1, figsize=(7, 2.4 * max(len(names), 1)),
                             squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=False):
        lines = [(f"pretrain/{name}", "training", {"lw": 1.2})]
        lines += [(f"validation/{part}/{name}", part.replace("_", " "),
                   {"lw": 1.0, "marker": "o", "ms": 3}) for part in parts]
        for key, label, style in lines:
            points = [(e["step"], e[key]) for e in entries if e.get(key) is not None]
            if points:
                ax.plot(*zip(*points, strict=True), label=label, **style)
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
        if parts:
            ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(f"DRP pre-training: {Path(logdir).name}", fontsize=10)
    fig.tight_layout()
    try:
        with atomic_write(out) as f:  # the format follows the suffix, as savefig(out) chose it
            fig.savefig(f, format=out.suffix.lstrip(".").lower() or "png", dpi=100)
    finally:
        plt.close(fig)
    return out


def validation_table(validation: dict[str, float]) -> str:
    """A markdown table of one validation pass (``validation/<part>/<metric>`` values): a row
    per metric, a column per part, and each held-out part's ratio to the training part."""
    parts = [p for p in VALIDATION_PARTS
             if any(k.startswith(f"validation/{p}/") for k in validation)]
    if not parts:
        return ""
    held = [p for p in parts if p != "train"] if "train" in parts else []
    header = ["metric", *(p.replace("_", " ") for p in parts),
              *(f"{p.replace('_', ' ')} / train" for p in held)]
    rows = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for metric in VALIDATION_METRICS:
        values = [validation.get(f"validation/{p}/{metric}") for p in parts]
        train = validation.get(f"validation/train/{metric}")
        ratios = [validation.get(f"validation/{p}/{metric}", math.nan) / train
                  if train else math.nan for p in held]
        rows.append("| " + " | ".join([metric, *(f"{v:.4g}" if v is not None else "-"
                                                  for v in values),
                                        *(f"{r:.2f}x" for r in ratios)]) + " |")
    return "\n".join(rows) + "\n"


def model_card(cfg: PretrainConfig, step: int, atomic: Any,
               validation: dict[str, float] | None = None,
               why: str = "the last step of the run") -> str:
    """The model_card.md of weights pre-trained by ``cfg`` for ``step`` steps; the model fields
    that differ from the preset (ablations, ``--set``) are listed, and the validation pass at
    that step where the corpus had a held-out split; ``why`` says why the weights are those of
    ``step``."""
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
        f"- atomic actions: {atomic}\n"
        f"- taken at step {step}: {why}\n\n"
        + (f"## Validation at step {step} (held-out split of the corpus)\n\n"
           f"{validation_table(validation)}\n" if validation else "")
        + "Load with `drp_models.load_pretrained(<this folder>)`.\n"
    )
