"""The paper's analysis figures from a pre-trained model and a set of clips (Section 12).

- :func:`open_loop_figure`: open-loop video prediction, ground truth against prediction (Fig. 15).
  The first frames are filtered with the posterior; the prior then rolls forward driven by the
  a^agg of the clip's own atomic actions.
- :func:`reconstruction_figure`: posterior image reconstructions against ground truth (Fig. 16).
- :func:`tsne_figure`: t-SNE of the recomposed motion representations a^agg, one point per clip
  (a^agg averaged over the clip's steps), coloured by clip label (Fig. 14).

``drp visualize --checkpoint PATH --data CACHE_OR_VIDEOS --out DIR`` writes all three. Raw videos
are extracted into ``--cache-dir`` (default ``DIR/atomic-cache``), never into the data folder,
which may be read-only. Bad input is one ``drp visualize: error: ...`` line and exit code 2.
"""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from drp_envs.atomic import ATOMIC_KEYS, FRAME_KEYS, TokenSpec
from drp_envs.output_paths import folder_problem
from drp_models.data.sampler import ClipSampler
from drp_models.model import DRPModel
from drp_models.networks import postprocess
from drp_models.runtime.atomic_write import atomic_write
from drp_models.runtime.command_errors import report, user_error_message
from drp_models.runtime.device import default_device
from drp_models.runtime.figures import pyplot

plt = pyplot()
CACHE_DIR = "atomic-cache"  # inside the output folder: where raw videos are extracted


def _save_png(fig: plt.Figure, out_png: Path) -> Path:
    with atomic_write(out_png) as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)
    return out_png


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: batch[k].to(device) for k in (*FRAME_KEYS, "is_first")}


def _agg_or_none(model: DRPModel, batch: dict) -> torch.Tensor | None:
    return model.aggregate(batch) if model.config.action_source == "mat" else None


def _image_grid(rows: Sequence[np.ndarray], row_labels: Sequence[str], out_png: Path, title: str):
    """Save rows of frames ([T, H, W, 3] uint8 each) as one labelled figure."""
    t = max(r.shape[0] for r in rows)
    h, w = rows[0].shape[1:3]
    fig, axes = plt.subplots(
        len(rows), 1, figsize=(max(4.0, 0.9 * t), 1.0 * len(rows) + 0.6), squeeze=False
    )
    for ax, row, label in zip(axes[:, 0], rows, row_labels, strict=True):
        pad = np.full((t - row.shape[0], h, w, 3), 255, np.uint8)
        strip = np.concatenate([pad, row], 0) if pad.shape[0] else row
        ax.imshow(np.concatenate(list(strip), axis=1))
        ax.set_yticks([])
        ax.set_xticks([(i + 0.5) * w for i in range(t)], [str(i) for i in range(t)], fontsize=6)
        ax.set_ylabel(label, rotation=0, ha="right", va="center", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save_png(fig, out_png)


@torch.no_grad()
def open_loop_figure(
    model: DRPModel, batch: dict, out_png: str | Path, context_steps: int = 5
) -> Path:
    """Fig. 15: for each clip, a ground-truth row and an open-loop prediction row."""
    model.eval()
    device = next(model.parameters()).device
    b = _to_device(batch, device)
    a_agg = _agg_or_none(model, b)
    horizon = b["pixels"].shape[1] - context_steps
    pred = model.dynamics.imagine_open_loop(
        b["pixels"], a_agg, b["is_first"], context_steps, horizon=horizon
    )
    pred_u8 = postprocess(pred).cpu().numpy()
    truth = b["pixels"].cpu().numpy()
    rows, labels = [], []
    for i in range(truth.shape[0]):
        rows += [truth[i], pred_u8[i]]
        labels += [f"GT {i}", f"pred {i}"]
    title = f"open-loop prediction after {context_steps} context frames (Fig. 15)"
    return _image_grid(rows, labels, Path(out_png), title)


@torch.no_grad()
def reconstruction_figure(model: DRPModel, batch: dict, out_png: str | Path) -> Path:
    """Fig. 16: posterior reconstructions of each clip under its ground truth."""
    model.eval()
    device = next(model.parameters()).device
    b = _to_device(batch, device)
    post, _ = model.dynamics.observe(b["pixels"], _agg_or_none(model, b), b["is_first"])
    recon = model.dynamics.decode(model.dynamics.rssm.feature(post), b["pixels"])
    recon_u8 = postprocess(recon).cpu().numpy()
    truth = b["pixels"].cpu().numpy()
    rows, labels = [], []
    for i in range(truth.shape[0]):
        rows += [truth[i], recon_u8[i]]
        labels += [f"GT {i}", f"recon {i}"]
    return _image_grid(rows, labels, Path(out_png), "image reconstruction (Fig. 16)")


def _wanted_labels(sampler: ClipSampler, labels: Sequence[str] | None) -> list[str]:
    """``labels`` (default: all of the corpus), checked against the corpus."""
    present = sorted({lab for lab in sampler.labels if lab is not None})
    if not present:
        raise ValueError("the corpus has no clip labels (a labels.json beside the videos), so "
                         "there is nothing to colour the t-SNE by")
    wanted = present if labels is None else list(labels)
    missing = [lab for lab in wanted if lab not in present]
    if missing or not wanted:
        raise ValueError(f"labels {missing or wanted} not in the corpus; it has: {present}")
    return wanted


@torch.no_grad()
def clip_motion_features(
    model: DRPModel, sampler: ClipSampler, labels: Sequence[str] | None = None,
    clips_per_label: int = 40, seed: int = 0,
) -> tuple[np.ndarray, list[str]]:
    """One a^agg vector per clip (mean over the clip's steps after the first) and its label.

    Clips are windows of ``sampler.seq_len`` frames drawn from the videos of each label
    (all labels present when ``labels`` is None).
    """
    if model.config.action_source != "mat":
        raise ValueError("the t-SNE of a^agg needs a model with a DAE (action_source='mat')")
    rng = np.random.default_rng(seed)
    wanted = _wanted_labels(sampler, labels)
    device = next(model.parameters()).device
    t = sampler.seq_len
    feats, out_labels = [], []
    for label in wanted:
        videos = [i for i, lab in enumerate(sampler.labels) if lab == label]
        for _ in range(clips_per_label):
            index = int(rng.choice(videos))
            start = int(rng.integers(sampler.video_length(index) - t + 1))
            clip = sampler.window(index, start)
            a_agg = model.mae.aggregate({k: clip[k].to(device) for k in ATOMIC_KEYS})
            feats.append(a_agg[0, 1:].mean(0).cpu().numpy())
            out_labels.append(label)
    return np.stack(feats), out_labels


def tsne_figure(
    features: np.ndarray, labels: Sequence[str], out_png: str | Path, seed: int = 0
) -> Path:
    """Fig. 14: a 2-D t-SNE of per-clip a^agg, coloured by label."""
    from sklearn.manifold import TSNE

    n = features.shape[0]
    if n < 4:
        raise ValueError(f"t-SNE needs at least 4 clips, got {n}")
    emb = TSNE(2, perplexity=min(30.0, (n - 1) / 3), random_state=seed, init="pca").fit_transform(
        features
    )
    names = sorted(set(labels))
    colours = plt.get_cmap("tab20" if len(names) > 10 else "tab10")
    markers = "os^Dv<>pXP"
    fig, ax = plt.subplots(figsize=(7.5 if len(names) > 6 else 5, 4.5))
    for i, label in enumerate(names):
        sel = np.array([lab == label for lab in labels])
        ax.scatter(emb[sel, 0], emb[sel, 1], s=14, label=label, color=colours(i % colours.N),
                   marker=markers[(i // colours.N) % len(markers)])
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("t-SNE of recomposed motion representations a^agg (Fig. 14)", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=1.3)
    fig.tight_layout()
    return _save_png(fig, Path(out_png))


def visualize(
    checkpoint: str | Path,
    data: str | Path,
    out_dir: str | Path,
    num_clips: int = 4,
    context_steps: int = 5,
    labels: Sequence[str] | None = None,
    clips_per_label: int = 40,
    seq_len: int = 25,
    seed: int = 0,
    device: torch.device | str | None = None,
    cache_dir: str | Path | None = None,
) -> dict[str, Path]:
    """Write ``open_loop.png``, ``reconstruction.png`` and ``tsne.png`` into ``out_dir``.

    ``data`` is an atomic-action cache or raw videos, extracted into ``cache_dir`` (default
    ``out_dir/atomic-cache``). ``seed`` fixes the clips, the sampled latents of Figs. 15 and 16
    and the t-SNE: the same inputs give the same figures. Bad arguments raise ValueError /
    FileNotFoundError before any work."""
    from drp_models.pretrained import load_pretrained, read_pretrained
    from drp_models.runtime.device import parse_device

    out = Path(out_dir)
    cache = Path(cache_dir) if cache_dir is not None else out / CACHE_DIR
    _check_arguments(out, data, cache, num_clips, context_steps, clips_per_label, seq_len)
    device = parse_device(device) if device is not None else default_device()
    info = read_pretrained(checkpoint)  # an unknown name fails before any extraction
    sampler = ClipSampler.from_data(data, cache_dir=cache, seq_len=seq_len, seed=seed)
    diffs = sampler.config.spec.differences(TokenSpec.from_model(info.config), ("clips", "model"))
    if diffs:
        raise ValueError(f"the clips of {data} do not fit the model: " + "; ".join(diffs))
    model = load_pretrained(info, device=device)
    labelled = any(lab is not None for lab in sampler.labels)
    if labels is not None:
        _wanted_labels(sampler, labels)  # a typo fails before any figure is drawn
    batch = sampler.sample(num_clips)
    cuda = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):  # the latents are sampled: seeded, state restored
        torch.manual_seed(seed)
        paths = {
            "open_loop": open_loop_figure(model, batch, out / "open_loop.png", context_steps),
            "reconstruction": reconstruction_figure(model, batch, out / "reconstruction.png"),
        }
    if model.config.action_source == "mat" and (labelled or labels is not None):
        feats, labs = clip_motion_features(model, sampler, labels, clips_per_label, seed)
        paths["tsne"] = tsne_figure(feats, labs, out / "tsne.png", seed)
    elif model.config.action_source == "mat":
        warnings.warn(f"the clips of {data} carry no labels (a labels.json beside the videos): "
                      "no t-SNE figure", stacklevel=2)
    return paths


def _check_arguments(out: Path, data: str | Path, cache: Path, num_clips: int,
                     context_steps: int, clips_per_label: int, seq_len: int) -> None:
    """Refuse bad arguments before any work: output folders that are files or lie under one,
    missing data, a cache that cannot be read (a foreign or damaged ``meta.json``)."""
    from drp_models.data.shards import is_cache, read_cache_config

    for option, folder in (("--out", out), ("--cache-dir", cache)):
        problem = folder_problem(folder)
        if problem is not None:
            raise ValueError(f"{option} {problem}; give a folder for the figures"
                             if option == "--out" else f"{option} {problem}")
    if not Path(data).exists():
        raise FileNotFoundError(f"--data {data} does not exist")
    if is_cache(Path(data)):
        read_cache_config(data)
    if num_clips < 1:
        raise ValueError(f"--clips must be >= 1, got {num_clips}")
    if clips_per_label < 1:
        raise ValueError(f"--clips-per-label must be >= 1, got {clips_per_label}")
    if seq_len < 2:
        raise ValueError(f"--seq-len must be >= 2, got {seq_len}")
    if not 1 <= context_steps < seq_len:
        raise ValueError(f"--context must be in [1, --seq-len={seq_len}), got {context_steps}")


def _run(args: argparse.Namespace) -> int:
    """``drp visualize``: bad input is one line on stderr and exit code 2."""
    try:
        paths = visualize(
            args.checkpoint, args.data, args.out, num_clips=args.clips,
            context_steps=args.context, labels=args.labels,
            clips_per_label=args.clips_per_label, seq_len=args.seq_len, seed=args.seed,
            device=args.device, cache_dir=args.cache_dir,
        )
    except (ValueError, FileNotFoundError) as err:
        return report("visualize", str(err).splitlines()[0] if str(err) else repr(err))
    except Exception as err:
        message = user_error_message(err)
        if message is None:
            raise
        return report("visualize", message)
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Register ``drp visualize``."""
    p = subparsers.add_parser(
        "visualize", help="write the paper's analysis figures (Figs. 14-16) from a checkpoint"
    )
    p.add_argument("--checkpoint", required=True, help="pretrained folder or shipped name")
    p.add_argument("--data", required=True, help="an extract cache or a folder of videos")
    p.add_argument("--out", required=True, help="output folder for the PNGs")
    p.add_argument("--clips", type=int, default=4, help="clips in Figs. 15 and 16")
    p.add_argument("--context", type=int, default=5, help="context frames before open loop")
    p.add_argument("--labels", nargs="+", default=None, help="clip labels for the t-SNE")
    p.add_argument("--clips-per-label", type=int, default=40)
    p.add_argument("--seq-len", type=int, default=25, help="frames per clip (T)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", default=None,
                   help=f"where raw videos are extracted (default OUT/{CACHE_DIR})")
    p.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    p.set_defaults(func=_run)
