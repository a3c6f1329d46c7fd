"""Pre-trained weights on disk: save a `DRPModel` and load it back, whole or in parts.

A pre-trained folder holds::

    model.safetensors   every tensor of the DRPModel (DAE + MAE decoder, latent dynamics model,
                        image encoder and decoder); the model config is also in its metadata
    config.json         {"format": "drp-pretrained", "version": 1, "model": <ModelConfig dict>,
                        "extra": {...}}  (extra: e.g. the atomic-action config and training steps)
    model_card.md       optional human-readable description

`load_pretrained` accepts a folder path (or the path of its model.safetensors) or the name of a
folder shipped inside the package (``drp_models/weights/<name>/``). The model is rebuilt from the
config and the tensors must match it exactly: otherwise a `PretrainedMismatchError` lists what
differs (missing / unexpected tensors, shape mismatches, config fields).

`read_pretrained` finds the folder and reads its config once, as a `PretrainedInfo` (the model
config, the training record in ``extra``); `load_pretrained` takes one as well as a name, and
the module it returns carries it as ``pretrained_info``, so a caller that needs the config, the
pre-training schedule or the atomic-action settings reads them there.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

from drp_models.config import ModelConfig, config_from_dict, config_to_dict
from drp_models.overrides import flatten
from drp_models.runtime.atomic_write import CorruptFileError, write_bytes, write_text
from drp_models.runtime.device import default_device

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
MODEL_CARD_FILE = "model_card.md"
FORMAT = "drp-pretrained"
FORMAT_VERSION = 1
SHIPPED_DIR = Path(__file__).resolve().parent / "weights"
COMPONENTS = ("all", "dae", "mae", "dynamics")


class PretrainedMismatchError(ValueError):
    """A weights file does not fit the model its config (or the caller) asks for."""


@dataclass(frozen=True)
class PretrainedInfo:
    """What a pre-trained folder says about its model (its config.json, read once).

    Attributes:
        folder: the folder holding model.safetensors and config.json.
        source: the name or path it was asked for by.
        meta: the whole config.json (``"model"``, ``"extra"``, format and version).
        config: the model config, built from ``meta["model"]``.
    """

    folder: Path
    source: str
    meta: dict[str, Any]
    config: ModelConfig

    @property
    def extra(self) -> dict[str, Any]:
        """What the writer recorded beside the model (atomic config, steps, pre-training)."""
        return self.meta.get("extra") or {}

    @property
    def schedule(self) -> str | None:
        """The pre-training schedule of the weights, when the folder records it."""
        return (self.extra.get("pretrain") or {}).get("schedule")


def shipped_names() -> list[str]:
    """Names of the pre-trained folders shipped inside the package (drp_models/weights/<name>/)."""
    if not SHIPPED_DIR.is_dir():
        return []
    return sorted(p.name for p in SHIPPED_DIR.iterdir() if (p / WEIGHTS_FILE).is_file())


def resolve_pretrained(name_or_path: str | Path) -> Path:
    """The weights folder: a path to it (or to its model.safetensors), or a shipped name."""
    path = Path(name_or_path).expanduser()
    if path.is_file() and path.name == WEIGHTS_FILE:
        path = path.parent
    if path.is_dir():
        if not (path / WEIGHTS_FILE).is_file():
            raise FileNotFoundError(
                f"{path} holds no {WEIGHTS_FILE}: not a folder written by save_pretrained"
            )
        return path
    names = shipped_names()
    if str(name_or_path) in names:
        return SHIPPED_DIR / str(name_or_path)
    listed = ", ".join(names) if names else "none in this install"
    raise ValueError(
        f"unknown pre-trained model {str(name_or_path)!r}: shipped names are [{listed}]; a path "
        f"to a folder written by save_pretrained (with {WEIGHTS_FILE} and {CONFIG_FILE}) also works"
    )


def config_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Fields where two config dicts differ, as 'dae.dim: 64 != 256' (nested keys dotted)."""
    fa, fb = flatten(a), flatten(b)
    diffs = []
    for key in sorted(set(fa) | set(fb)):
        va, vb = fa.get(key, "<absent>"), fb.get(key, "<absent>")
        if va != vb:
            diffs.append(f"{key}: {va!r} != {vb!r}")
    return diffs


def state_differences(
    expected: dict[str, torch.Tensor], found: dict[str, torch.Tensor]
) -> list[str]:
    """Missing, unexpected and shape-mismatched tensors between a model's state and a file."""
    problems = []
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    if missing:
        problems.append(f"missing tensors ({len(missing)}): {', '.join(missing[:20])}"
                        + (" ..." if len(missing) > 20 else ""))
    if unexpected:
        problems.append(f"unexpected tensors ({len(unexpected)}): {', '.join(unexpected[:20])}"
                        + (" ..." if len(unexpected) > 20 else ""))
    shapes = [
        f"{k}: file {tuple(found[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(found))
        if tuple(found[k].shape) != tuple(expected[k].shape)
    ]
    if shapes:
        problems.append(f"shape mismatches ({len(shapes)}): " + "; ".join(shapes[:20])
                        + (" ..." if len(shapes) > 20 else ""))
    return problems


def save_pretrained(
    model: torch.nn.Module,
    directory: str | Path,
    extra: dict[str, Any] | None = None,
    model_card: str | None = None,
) -> Path:
    """Write ``model`` (a DRPModel) as model.safetensors + config.json (+ model_card.md) in
    ``directory``; returns the folder. Each file is written atomically (`atomic_write`), with the
    usual file mode."""
    config = getattr(model, "config", None)
    if not isinstance(config, ModelConfig):
        raise ValueError(f"save_pretrained expects a DRPModel (with .config), got {type(model)}")
    directory = Path(directory)
    model_dict = config_to_dict(config)
    # clone(): safetensors refuses tensors that share storage; the copies are independent.
    tensors = {k: v.detach().to("cpu").clone().contiguous() for k, v in model.state_dict().items()}
    # Serialised in memory and written by atomic_write: safetensors' own save_file makes 0600
    # files and reports a full disk as its own error.
    write_bytes(directory / WEIGHTS_FILE, safetensors_bytes(
        tensors, metadata={"format": FORMAT, "config": json.dumps(model_dict)}))
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "model": model_dict, "extra": extra or {}}
    write_text(directory / CONFIG_FILE, json.dumps(meta, indent=2, sort_keys=True, default=str)
               + "\n")
    if model_card is not None:
        write_text(directory / MODEL_CARD_FILE, model_card)
    return directory


def read_pretrained(name_or_path: str | Path | PretrainedInfo) -> PretrainedInfo:
    """Find a pre-trained folder and read its config.json, checked for format; the model config
    in it must fit this code's `ModelConfig` (else `PretrainedMismatchError`)."""
    if isinstance(name_or_path, PretrainedInfo):
        return name_or_path
    folder = resolve_pretrained(name_or_path)
    path = folder / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{folder} has no {CONFIG_FILE} beside {WEIGHTS_FILE}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or "model" not in meta:
        raise ValueError(f"{path} is not a DRP pre-trained config (expected format {FORMAT!r})")
    try:
        config = config_from_dict(meta["model"])
    except (ValueError, TypeError) as err:
        raise PretrainedMismatchError(
            f"{path}: model config does not match this code's ModelConfig: {err}") from err
    return PretrainedInfo(folder, str(name_or_path), meta, config)


def _read_weights(weights: Path, metadata_only: bool = False) -> Any:
    """The stored config string (``metadata_only``) or every tensor of a model.safetensors;
    a file cut short or damaged raises `CorruptFileError` naming it."""
    try:
        if metadata_only:
            with safe_open(str(weights), framework="pt") as f:
                return (f.metadata() or {}).get("config")
        return load_file(str(weights), device="cpu")
    except (SafetensorError, OSError, ValueError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise CorruptFileError(weights, f"safetensors file cut short or damaged: {first}"
                               ) from err


def load_pretrained(
    name_or_path: str | Path | PretrainedInfo,
    component: str = "all",
    device: str | torch.device | None = None,
    expected: ModelConfig | None = None,
) -> torch.nn.Module:
    """Load pre-trained weights.

    Args:
        name_or_path: a folder written by `save_pretrained` (or its model.safetensors), a
            shipped name (see `shipped_names`), or what `read_pretrained` returned for one.
        component: "all" -> the DRPModel; "dae" -> its DualAttentionEncoder; "mae" -> the
            MotionMAE (encoder + MAE decoder); "dynamics" -> the LatentDynamicsModel.
        device: where to put it (default: `default_device()`).
        expected: if given, the stored model config must equal it (else the differing fields are
            listed in the error).

    Returns the module in eval mode (call ``.train()`` to fine-tune it), with the folder's
    `PretrainedInfo` as its ``pretrained_info`` attribute.
    Raises PretrainedMismatchError when the file does not fit the model its config describes.
    """
    from drp_models.model import DRPModel

    if component not in COMPONENTS:
        raise ValueError(f"component must be one of {COMPONENTS}, got {component!r}")
    info = read_pretrained(name_or_path)
    folder, cfg = info.folder, info.config
    weights = folder / WEIGHTS_FILE
    problems = []
    stored = _read_weights(weights, metadata_only=True)
    if stored is not None:
        diffs = config_differences(info.meta["model"], json.loads(stored))
        if diffs:
            problems.append(f"{CONFIG_FILE} and {WEIGHTS_FILE} disagree on config fields "
                            f"(config.json != weights): " + "; ".join(diffs))
    if expected is not None:
        diffs = config_differences(config_to_dict(expected), config_to_dict(cfg))
        if diffs:
            problems.append("config fields differ from the expected config (expected != file): "
                            + "; ".join(diffs))
    model = DRPModel(cfg)
    tensors = _read_weights(weights)
    problems += state_differences(model.state_dict(), tensors)
    if problems:
        raise PretrainedMismatchError(
            f"pre-trained weights in {folder} do not match the model:\n  - "
            + "\n  - ".join(problems)
        )
    model.load_state_dict(tensors, strict=True)
    model.to(torch.device(device) if device is not None else default_device())
    model.eval()
    parts = {"all": model, "dae": model.mae.encoder, "mae": model.mae,
             "dynamics": model.dynamics}
    module = parts[component]
    module.pretrained_info = info
    return module
