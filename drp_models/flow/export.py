"""ONNX export of the flow network, for :mod:`drp_envs.atomic.learned_flow` (which runs it
without torch).

The graph takes ``frame1``, ``frame2`` float32 [B, 3, S, S] (RGB, 0..255) with a dynamic batch
axis and returns ``flow`` float32 [B, 2, S, S]; the network's configuration and the side it was
exported for are stored in the model's metadata (``drp_flow_config``, ``image_size``).
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import torch

from drp_models.flow.net import ExportWrapper

OPSET = 18


def export_onnx(net: torch.nn.Module, path: str | Path, image_size: int = 64) -> Path:
    """Write ``net`` (in eval mode, on the CPU) as an ONNX file at ``path``."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = ExportWrapper(net).eval().cpu()
    example = torch.zeros(1, 3, image_size, image_size)
    buffer = io.BytesIO()
    with warnings.catch_warnings():  # the exporter's notes on its own internals
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            (example, example),
            buffer,
            input_names=["frame1", "frame2"],
            output_names=["flow"],
            dynamic_axes={"frame1": {0: "batch"}, "frame2": {0: "batch"}, "flow": {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load_from_string(buffer.getvalue())
    for key, value in (
        ("drp_flow_config", json.dumps(net.config.to_dict())),
        ("image_size", str(image_size)),
    ):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(model.SerializeToString())
    tmp.replace(path)
    return path
