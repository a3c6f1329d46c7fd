"""End-point error of the learned flow, DIS and zero flow on each held-out body.

Scores dense flow against the exact flow over the robot's pixels of the first frame of every
pair (all of them, occluded or not, as ``benchmarks/atomic_accuracy.py`` scores the tokens), on
the raw frames and on frames blanked outside the dilated masks (what the environments'
``flow_on_foreground`` shows the estimator). Every estimator runs through
:meth:`drp_envs.atomic.AtomicActionExtractor.estimate_flows`, i.e. exactly as the extractor
runs it.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from drp_envs.atomic import AtomicActionExtractor, AtomicConfig
from drp_models.flow.data import PairSet
from drp_models.flow.train import foreground_epe, predict


class TorchFlow:
    """A run's network as a batched flow estimator (torch; for evaluation before export)."""

    def __init__(self, net) -> None:
        self.net = net

    def batch(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        return predict(self.net, np.stack([prev_rgb, next_rgb], axis=1))

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        return self.batch(prev_rgb[None], next_rgb[None])[0]


def score(flow, pairs: PairSet, blank: bool) -> dict[str, float]:
    """Foreground EPE of one estimator over ``pairs`` (blanked or raw frames)."""
    ext = AtomicActionExtractor(replace(AtomicConfig(), flow_on_foreground=blank), flow=flow)
    masks = (pairs.foreground[:, 0], pairs.foreground[:, 1])
    est = ext.estimate_flows(pairs.frames[:, 0], pairs.frames[:, 1], *masks)
    return foreground_epe(np.asarray(est, np.float32), pairs)


def evaluate_bodies(
    data: Path, run: str | Path | None = None, onnx: str | Path | None = None
) -> list[dict]:
    """Rows per body of ``data/val`` and ``data/target``: median EPE of the network (``onnx``
    if given, else the run's checkpoint), default DIS and zero flow, raw and blanked."""
    from drp_envs.atomic import DISFlow
    from drp_envs.atomic.learned_flow import LearnedFlow

    if onnx is not None:
        learned = LearnedFlow(onnx)
    else:
        from drp_models.flow.train import load_net

        learned = TorchFlow(load_net(run))
    cfg = AtomicConfig()
    dis = DISFlow(cfg.dis_preset, cfg.dis_refinement, cfg.dis_patch_stride)
    rows = []
    for split in ("val", "target"):
        for path in sorted((Path(data) / split).glob("*.npz")):
            pairs = PairSet.load(path)
            row = {"split": split, "body": path.stem, "pairs": len(pairs)}
            for name, flow in (("learned", learned), ("dis", dis)):
                for blank in (False, True):
                    epe = score(flow, pairs, blank)
                    key = f"{name}{'_blank' if blank else ''}"
                    row[key], row[f"{key}_mean"] = epe["median"], epe["mean"]
            row["zero"], row["zero_mean"] = epe["zero_median"], epe["zero_mean"]
            rows.append(row)
    return rows


def format_table(rows: list[dict]) -> str:
    """A markdown table of :func:`evaluate_bodies` rows (median EPE px, ratio to zero flow)."""
    lines = [
        "| split | body | pairs | zero | DIS | DIS blanked | learned | learned blanked |"
        " learned/zero (blanked) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['body']} | {r['pairs']} | {r['zero']:.3f} | {r['dis']:.3f} | "
            f"{r['dis_blank']:.3f} | {r['learned']:.3f} | {r['learned_blank']:.3f} | "
            f"{r['learned_blank'] / max(r['zero'], 1e-9):.2f} |"
        )
    return "\n".join(lines)
