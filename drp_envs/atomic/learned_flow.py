"""The learned optical flow, run without torch: the shipped ONNX network on onnxruntime or OpenCV.

The network (:mod:`drp_models.flow`, a small RAFT-style net) was trained on the simulators'
exact flow of bodies that are not evaluation targets; ``weights/flow.onnx`` beside this file
holds it and ``weights/MODEL_CARD.md`` says how it was made and how well it does. It takes
64 x 64 RGB frames; other sizes are resized to 64 x 64 and the flow is resized back (and
rescaled to the frame's pixels).

Runtimes: ``"onnxruntime"`` (a dependency of the package; faster on these CPUs, see
docs/atomic.md) or ``"opencv"`` (``cv2.dnn``, which the package has anyway); ``"auto"`` takes
onnxruntime when it imports, else OpenCV. Either runs the same graph, on one thread by default
(the environments parallelize over processes). :meth:`LearnedFlow.batch` runs many pairs in one
call (``drp extract`` passes a whole clip).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

WEIGHTS = Path(__file__).with_name("weights") / "flow.onnx"
NET_SIZE = 64  # the side the network takes
RUNTIMES = ("auto", "onnxruntime", "opencv")
BATCH = 64  # pairs per network call in batch(): bounds the memory of one call


def _onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


class LearnedFlow:
    """A :class:`~drp_envs.atomic.FlowEstimator` that runs the learned flow network.

    Args:
        path: the ONNX file (default: the shipped weights).
        runtime: ``"auto"``, ``"onnxruntime"`` or ``"opencv"``.
        threads: intra-op threads of the runtime (OpenCV's is process-wide, see
            :class:`~drp_envs.atomic.AtomicActionExtractor`'s ``opencv_threads``).
    """

    def __init__(
        self, path: str | Path | None = None, runtime: str = "auto", threads: int = 1
    ) -> None:
        if runtime not in RUNTIMES:
            raise ValueError(f"LearnedFlow runtime must be one of {RUNTIMES}, got {runtime!r}")
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"LearnedFlow threads must be an int >= 1, got {threads!r}")
        self.path = Path(path) if path is not None else WEIGHTS
        if not self.path.is_file():
            raise FileNotFoundError(
                f"no flow network at {self.path}; the package ships it as "
                "drp_envs/atomic/weights/flow.onnx (python -m drp_models.flow export writes it)"
            )
        if runtime == "auto":
            runtime = "onnxruntime" if _onnxruntime_available() else "opencv"
        self.runtime, self.threads = runtime, threads
        if runtime == "onnxruntime":
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
            options.log_severity_level = 3
            self._session = ort.InferenceSession(
                str(self.path), options, providers=["CPUExecutionProvider"]
            )
        else:
            self._net = cv2.dnn.readNetFromONNX(str(self.path))

    def __getstate__(self) -> dict:
        # Runtime sessions do not pickle; the file and settings rebuild one.
        return {"path": str(self.path), "runtime": self.runtime, "threads": self.threads}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["runtime"], state["threads"])

    def _run(self, first: np.ndarray, second: np.ndarray) -> np.ndarray:
        """float32 [B, 3, 64, 64] pairs -> flow float32 [B, 2, 64, 64]."""
        if self.runtime == "onnxruntime":
            return self._session.run(None, {"frame1": first, "frame2": second})[0]
        self._net.setInput(first, "frame1")
        self._net.setInput(second, "frame2")
        return np.asarray(self._net.forward(), np.float32)

    def batch(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        """Flows float32 [N, H, W, 2] of N pairs of uint8 RGB frames [N, H, W, 3]."""
        prev_rgb, next_rgb = np.asarray(prev_rgb), np.asarray(next_rgb)
        if prev_rgb.shape != next_rgb.shape or prev_rgb.ndim != 4 or prev_rgb.shape[-1] != 3:
            raise ValueError(
                f"LearnedFlow.batch takes two [N, H, W, 3] arrays of one shape, got "
                f"{prev_rgb.shape} and {next_rgb.shape}"
            )
        n, h, w = prev_rgb.shape[:3]
        resize = (h, w) != (NET_SIZE, NET_SIZE)
        out = np.empty((n, h, w, 2), np.float32)
        for start in range(0, n, BATCH):
            pairs = []
            for frames in (prev_rgb[start : start + BATCH], next_rgb[start : start + BATCH]):
                if resize:
                    frames = np.stack(
                        [cv2.resize(f, (NET_SIZE, NET_SIZE), interpolation=cv2.INTER_AREA)
                         for f in frames]
                    )
                pairs.append(np.ascontiguousarray(frames.transpose(0, 3, 1, 2), np.float32))
            flow = self._run(*pairs).transpose(0, 2, 3, 1)
            if resize:
                scale = np.array([w / NET_SIZE, h / NET_SIZE], np.float32)
                flow = np.stack(
                    [cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) for f in flow]
                ) * scale
            out[start : start + len(flow)] = flow
        return out

    def __call__(self, prev_rgb: np.ndarray, next_rgb: np.ndarray) -> np.ndarray:
        return self.batch(prev_rgb[None], next_rgb[None])[0]
