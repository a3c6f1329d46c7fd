"""The video-based intrinsic bonus of APV/IPV, which DRP adds to the reward target.

Following APV (Seo et al., 2022) as used by IPV and DRP (docs/paper.md):

1. average the pre-trained model's features over ``avg_window`` (5) consecutive steps;
2. project the average to ``proj_dim`` (128) dimensions with a fixed random Gaussian matrix;
3. push the projections into a FIFO queue of ``queue_size`` (4096) entries;
4. the raw bonus of each step is the mean Euclidean distance to its ``k`` (16) nearest queue
   entries (the queue already holds the batch, so a step counts itself: the reference
   implementation does the same);
5. divide by a running mean of ``|bonus|`` (momentum 0.99, starting at 1).

The window of step ``t`` covers steps ``t .. t + avg_window - 1`` as in the reference, where the
reward target is then cut to ``T - avg_window + 1`` steps. Our output keeps all ``T`` steps: the
last ``avg_window - 1`` steps average the steps that remain in the sequence.
"""

from __future__ import annotations

import torch


class IntrinsicBonus:
    """kNN novelty of averaged, randomly projected features against a FIFO queue.

    Args:
        feature_dim: F, size of the features passed in.
        proj_dim: size of the random projection (128).
        k: number of nearest neighbours (16).
        queue_size: entries kept in the queue (4096).
        avg_window: steps averaged before projection (5).
        seed: seed of the projection matrix.
        device: where the projection, queue and distances live (default CPU).
        norm_momentum: momentum of the running mean of ``|bonus|``.
        norm_init: initial value of that running mean.
        eps: added to the running mean before dividing.
    """

    def __init__(
        self,
        feature_dim: int,
        proj_dim: int = 128,
        k: int = 16,
        queue_size: int = 4096,
        avg_window: int = 5,
        seed: int = 0,
        device: torch.device | str | None = None,
        norm_momentum: float = 0.99,
        norm_init: float = 1.0,
        eps: float = 1e-8,
    ) -> None:
        for name, value in (
            ("feature_dim", feature_dim),
            ("proj_dim", proj_dim),
            ("k", k),
            ("queue_size", queue_size),
            ("avg_window", avg_window),
        ):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 0.0 <= norm_momentum <= 1.0:
            raise ValueError(f"norm_momentum must be in [0, 1], got {norm_momentum}")
        self.feature_dim = int(feature_dim)
        self.proj_dim = int(proj_dim)
        self.k = int(k)
        self.queue_size = int(queue_size)
        self.avg_window = int(avg_window)
        self.norm_momentum = float(norm_momentum)
        self.eps = float(eps)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        generator = torch.Generator().manual_seed(int(seed))
        projection = torch.randn(self.feature_dim, self.proj_dim, generator=generator)
        self.projection = (projection / self.proj_dim).to(self.device)  # fixed, never trained
        self.queue = torch.zeros(self.queue_size, self.proj_dim, device=self.device)
        self.queue_ptr = 0
        self.queue_count = 0
        self.magnitude = torch.tensor(float(norm_init), device=self.device)

    def to(self, device: torch.device | str) -> IntrinsicBonus:
        """Move the projection, queue and normaliser to ``device``."""
        self.device = torch.device(device)
        self.projection = self.projection.to(self.device)
        self.queue = self.queue.to(self.device)
        self.magnitude = self.magnitude.to(self.device)
        return self

    def _window_mean(self, features: torch.Tensor) -> torch.Tensor:
        """[B, T, F] -> mean over steps t .. t + avg_window - 1 (fewer at the end)."""
        steps = features.shape[1]
        zero = torch.zeros_like(features[:, :1])
        csum = torch.cat([zero, features.cumsum(dim=1)], dim=1)  # csum[:, i] = sum of first i
        start = torch.arange(steps, device=features.device)
        end = torch.clamp(start + self.avg_window, max=steps)
        total = csum[:, end] - csum[:, start]
        return total / (end - start).to(features.dtype)[None, :, None]

    def _enqueue(self, points: torch.Tensor) -> None:
        points = points[-self.queue_size :]
        n = len(points)
        idx = (self.queue_ptr + torch.arange(n, device=self.device)) % self.queue_size
        self.queue[idx] = points
        self.queue_ptr = (self.queue_ptr + n) % self.queue_size
        self.queue_count = min(self.queue_count + n, self.queue_size)

    @torch.no_grad()
    def __call__(self, features: torch.Tensor) -> torch.Tensor:
        """Features ``[B, T, F]`` -> normalised bonus ``[B, T]`` (>= 0); updates queue and norm."""
        if features.ndim != 3 or features.shape[-1] != self.feature_dim:
            raise ValueError(
                f"features must have shape [B, T, {self.feature_dim}], got {tuple(features.shape)}"
            )
        batch, steps = features.shape[:2]
        feats = features.detach().to(self.device, torch.float32)
        points = (self._window_mean(feats) @ self.projection).reshape(batch * steps, -1)
        self._enqueue(points)
        queue = self.queue[: self.queue_count]
        dist = torch.cdist(points, queue)  # [B*T, N]
        nearest = torch.topk(dist, k=min(self.k, len(queue)), dim=1, largest=False).values
        bonus = nearest.mean(dim=1)
        m = self.norm_momentum
        self.magnitude = m * self.magnitude + (1.0 - m) * bonus.abs().mean()
        bonus = bonus / (self.magnitude + self.eps)
        return bonus.reshape(batch, steps).to(features.device)

    def state_dict(self) -> dict:
        """Projection, queue, its pointers and the normaliser (tensors on CPU)."""
        return {
            "projection": self.projection.cpu(),
            "queue": self.queue.cpu(),
            "queue_ptr": self.queue_ptr,
            "queue_count": self.queue_count,
            "magnitude": self.magnitude.cpu(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; shapes must match this instance."""
        if tuple(state["projection"].shape) != (self.feature_dim, self.proj_dim):
            raise ValueError(
                f"projection has shape {tuple(state['projection'].shape)}, expected "
                f"({self.feature_dim}, {self.proj_dim})"
            )
        if tuple(state["queue"].shape) != (self.queue_size, self.proj_dim):
            raise ValueError(
                f"queue has shape {tuple(state['queue'].shape)}, expected "
                f"({self.queue_size}, {self.proj_dim})"
            )
        self.projection = state["projection"].to(self.device, torch.float32)
        self.queue = state["queue"].to(self.device, torch.float32)
        self.queue_ptr = int(state["queue_ptr"])
        self.queue_count = int(state["queue_count"])
        self.magnitude = torch.as_tensor(state["magnitude"], dtype=torch.float32).to(self.device)
