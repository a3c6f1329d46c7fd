"""Two small optical-flow networks for 64 x 64 frames, trained on the simulators' exact flow.

:class:`UNetFlow` (``arch="unet"``) is the one shipped: an encoder-decoder that regresses the
flow directly (see its docstring). :class:`FlowNet` (``arch="raft"``) is the RAFT-style
candidate it was measured against (docs/atomic.md: at equal training time on these CPUs it had
not yet left zero flow's error, and it costs twice as much a pair). It follows RAFT (Teed and
Deng, 2020) at a size a CPU runs in milliseconds:

1. One encoder trunk (instance-normalized) maps each frame to features at 1/``stride`` of its
   side; 1 x 1 heads give the correlation features of both frames and, from the first, the
   GRU's initial state and context.
2. All-pairs correlation of the two frames' features, pooled into a ``levels``-level pyramid
   over the second frame's positions.
3. ``iterations`` updates of the flow at that resolution: each looks up the correlation around
   where the current flow points (a (2 ``radius`` + 1)^2 window per level), encodes it with the
   flow, and a convolutional GRU proposes a flow increment.
4. Convex upsampling to full resolution: each full-resolution pixel is a learned convex
   combination of the 3 x 3 coarse neighbours' flows.

The correlation lookup is bilinear sampling written as two small matrix products with "tent"
weights (``max(0, 1 - |x - i|)``) rather than ``grid_sample``, and the 3 x 3 neighbourhoods are
slices of a padded tensor, so the exported ONNX graph holds only MatMul, Conv and elementwise
operators that every runtime has.

Both take RGB frames as float tensors [B, 3, H, W] with values 0..255 (H, W divisible by 8)
and return flow [B, 2, H, W] in pixels, ``(dx, dy)`` as in :mod:`drp_envs.atomic.flow`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class FlowNetConfig:
    """Size of the network.

    Attributes:
        stride: the encoders' downsampling (4: 16 x 16 features at 64 x 64).
        feature_dim: channels of the correlation features.
        context_dim: channels of the context features fed to every update.
        hidden_dim: channels of the GRU state.
        width: channels of the encoders' hidden layers.
        levels: levels of the correlation pyramid.
        radius: lookup radius at each level (a (2 r + 1)^2 window).
        iterations: flow updates.
        norm: instance normalization in the encoder (RAFT's feature encoder has it).
        arch: ``"raft"`` (the design of the module docstring) or ``"unet"`` (the smaller
            alternative it was measured against: :class:`UNetFlow`, which uses ``width``
            alone).
    """

    stride: int = 4
    feature_dim: int = 32
    context_dim: int = 16
    hidden_dim: int = 32
    width: int = 48
    levels: int = 3
    radius: int = 3
    iterations: int = 4
    norm: bool = True
    arch: str = "raft"

    def __post_init__(self) -> None:
        if self.arch not in ("raft", "unet"):
            raise ValueError(f"FlowNetConfig.arch must be 'raft' or 'unet', got {self.arch!r}")
        if self.stride not in (2, 4, 8):
            raise ValueError(f"FlowNetConfig.stride must be 2, 4 or 8, got {self.stride!r}")
        for name in ("feature_dim", "context_dim", "hidden_dim", "width", "levels", "iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FlowNetConfig.{name} must be an int >= 1, got {value!r}")
        if isinstance(self.radius, bool) or not isinstance(self.radius, int) or self.radius < 0:
            raise ValueError(f"FlowNetConfig.radius must be an int >= 0, got {self.radius!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class _Residual(nn.Module):
    def __init__(self, channels: int, norm: bool) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.norm1 = nn.InstanceNorm2d(channels) if norm else nn.Identity()
        self.norm2 = nn.InstanceNorm2d(channels) if norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(x + y)


class _Encoder(nn.Module):
    """Shared by both frames: a stride-2 stem, a convolution at that scale, then a stride-2
    convolution and a residual block per further halving; 1 x 1 heads for the correlation
    features and (frame 1 only) the GRU's initial state and context."""

    def __init__(self, cfg: FlowNetConfig) -> None:
        super().__init__()
        half = cfg.width // 2
        layers: list[nn.Module] = [
            nn.Conv2d(3, half, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(half, half, 3, padding=1), nn.ReLU(),
        ]
        channels = half
        for _ in range({2: 0, 4: 1, 8: 2}[cfg.stride]):
            layers += [nn.Conv2d(channels, cfg.width, 3, stride=2, padding=1), nn.ReLU()]
            channels = cfg.width
        layers.append(_Residual(channels, cfg.norm))
        self.trunk = nn.Sequential(*layers)
        self.features = nn.Conv2d(channels, cfg.feature_dim, 1)
        self.context = nn.Conv2d(channels, cfg.hidden_dim + cfg.context_dim, 1)


def _neighbours(x: torch.Tensor) -> torch.Tensor:
    """[B, C, H, W] -> [B, C, 9, H, W]: each pixel's 3 x 3 neighbourhood (zero outside)."""
    h, w = x.shape[-2:]
    padded = F.pad(x, (1, 1, 1, 1))
    return torch.stack(
        [padded[:, :, i : i + h, j : j + w] for i in range(3) for j in range(3)], dim=2
    )


def _tent(centres: torch.Tensor, radius: int, size: int) -> torch.Tensor:
    """Bilinear weights [Q, 2r + 1, size] of the window positions ``centres + d`` (d = -r..r)
    over the grid 0..size-1 (zero weight outside: zero padding)."""
    offsets = torch.arange(-radius, radius + 1, dtype=centres.dtype, device=centres.device)
    grid = torch.arange(size, dtype=centres.dtype, device=centres.device)
    where = centres[:, None, None] + offsets[None, :, None]
    return F.relu(1.0 - torch.abs(where - grid[None, None, :]))


class _Update(nn.Module):
    """Motion encoder + convolutional GRU (1 x 1 gates, 3 x 3 candidate) + flow head."""

    def __init__(self, cfg: FlowNetConfig) -> None:
        super().__init__()
        corr_dim = cfg.levels * (2 * cfg.radius + 1) ** 2
        h, c = cfg.hidden_dim, cfg.context_dim
        self.corr = nn.Conv2d(corr_dim, 32, 1)
        self.flow = nn.Conv2d(2, 16, 3, padding=1)
        self.motion = nn.Conv2d(32 + 16, 30, 3, padding=1)
        gru_in = c + 30 + 2
        self.zr = nn.Conv2d(h + gru_in, 2 * h, 1)
        self.q = nn.Conv2d(h + gru_in, h, 3, padding=1)
        self.flow_head = nn.Sequential(
            nn.Conv2d(h, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 2, 3, padding=1)
        )

    def forward(
        self, hidden: torch.Tensor, context: torch.Tensor, corr: torch.Tensor, flow: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        c = F.relu(self.corr(corr))
        f = F.relu(self.flow(flow))
        motion = torch.cat([F.relu(self.motion(torch.cat([c, f], 1))), flow], 1)
        x = torch.cat([context, motion], 1)
        z, r = torch.sigmoid(self.zr(torch.cat([hidden, x], 1))).chunk(2, 1)
        q = torch.tanh(self.q(torch.cat([r * hidden, x], 1)))
        hidden = (1 - z) * hidden + z * q
        return hidden, self.flow_head(hidden)


class FlowNet(nn.Module):
    """The flow network (see the module docstring).

    Args:
        config: its size (default :class:`FlowNetConfig`).
    """

    def __init__(self, config: FlowNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or FlowNetConfig()
        self.encoder = _Encoder(cfg)
        self.update = _Update(cfg)
        self.mask_head = nn.Sequential(
            nn.Conv2d(cfg.hidden_dim, 32, 3, padding=1), nn.ReLU(),
            nn.Conv2d(32, 9 * cfg.stride**2, 1),
        )

    def _pyramid(self, f1: torch.Tensor, f2: torch.Tensor) -> list[torch.Tensor]:
        """All-pairs correlation [B * H * W, H_l, W_l] at each level."""
        b, c, h, w = f1.shape
        corr = torch.matmul(f1.flatten(2).transpose(1, 2), f2.flatten(2)) / c**0.5
        level = corr.reshape(b * h * w, 1, h, w)
        out = [level[:, 0]]
        for _ in range(self.config.levels - 1):
            level = F.avg_pool2d(level, 2, stride=2)
            out.append(level[:, 0])
        return out

    def _lookup(self, pyramid: list[torch.Tensor], coords: torch.Tensor) -> torch.Tensor:
        """Correlation windows around ``coords`` [B, 2, H, W] (x, y in feature pixels):
        [B, levels * (2r + 1)^2, H, W]."""
        b, _, h, w = coords.shape
        r = self.config.radius
        flat = coords.permute(0, 2, 3, 1).reshape(b * h * w, 2)
        windows = []
        for lvl, corr in enumerate(pyramid):
            scale = 2.0**lvl
            x = (flat[:, 0] + 0.5) / scale - 0.5
            y = (flat[:, 1] + 0.5) / scale - 0.5
            wx = _tent(x, r, corr.shape[2])  # [Q, 2r+1, W_l]
            wy = _tent(y, r, corr.shape[1])  # [Q, 2r+1, H_l]
            window = torch.matmul(torch.matmul(wy, corr), wx.transpose(1, 2))  # [Q, dy, dx]
            windows.append(window.reshape(b, h, w, -1))
        return torch.cat(windows, -1).permute(0, 3, 1, 2)

    def _upsample(self, flow: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Convex upsampling of coarse ``flow`` [B, 2, H, W] by the stride."""
        b, _, h, w = flow.shape
        s = self.config.stride
        weights = torch.softmax(mask.reshape(b, 1, 9, s, s, h, w), dim=2)
        near = _neighbours(s * flow).reshape(b, 2, 9, 1, 1, h, w)
        up = (weights * near).sum(2)  # [B, 2, s, s, H, W]
        return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, h * s, w * s)

    def forward(
        self, frame1: torch.Tensor, frame2: torch.Tensor, every: bool = True
    ) -> list[torch.Tensor]:
        """Flow estimates [B, 2, H, W]: after each update when ``every`` (training; the
        intermediate ones upsampled bilinearly), else the last alone (the answer)."""
        cfg = self.config
        x1, x2 = frame1 / 127.5 - 1.0, frame2 / 127.5 - 1.0
        b = x1.shape[0]
        trunk = self.encoder.trunk(torch.cat([x1, x2], 0))
        feats = self.encoder.features(trunk)
        f1, f2 = feats[:b], feats[b:]
        hidden, context = torch.split(
            self.encoder.context(trunk[:b]), [cfg.hidden_dim, cfg.context_dim], 1
        )
        hidden, context = torch.tanh(hidden), F.relu(context)
        pyramid = self._pyramid(f1, f2)
        h, w = f1.shape[-2:]
        ys, xs = torch.meshgrid(
            torch.arange(h, dtype=x1.dtype), torch.arange(w, dtype=x1.dtype), indexing="ij"
        )
        base = torch.stack([xs, ys])[None].to(x1.device)
        flow = torch.zeros(b, 2, h, w, dtype=x1.dtype, device=x1.device)
        out = []
        for i in range(cfg.iterations):
            corr = self._lookup(pyramid, base + flow)
            hidden, delta = self.update(hidden, context, corr, flow)
            flow = flow + delta
            if every and i < cfg.iterations - 1:
                up = F.interpolate(flow, scale_factor=cfg.stride, mode="bilinear")
                out.append(cfg.stride * up)
        out.append(self._upsample(flow, 0.25 * self.mask_head(hidden)))
        return out


class UNetFlow(nn.Module):
    """The smaller alternative: an encoder-decoder that regresses the flow directly.

    The input is both frames and their difference (9 channels); four levels (1, 1/2, 1/4, 1/8
    of the side, ``width`` / 4, / 2, x 1, x 4 / 3 channels); the decoder predicts the flow at
    1/8 and refines it at each finer level from the upsampled estimate, the decoder features
    and the encoder's skip connection. No correlation volume: its receptive field (about 60
    pixels) covers the motions of 64 x 64 frames, and the full-resolution levels see the
    sub-pixel changes that small motions make.
    """

    def __init__(self, config: FlowNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or FlowNetConfig(arch="unet")
        c = [max(4, round(cfg.width * f)) for f in (0.25, 0.5, 1.0, 4 / 3)]
        self.stem = nn.Conv2d(9, c[0], 3, padding=1)
        self.down = nn.ModuleList()
        for a, b in zip(c[:-1], c[1:], strict=True):
            self.down.append(nn.Sequential(
                nn.Conv2d(a, b, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(b, b, 3, padding=1), nn.ReLU(),
            ))
        self.head = nn.Conv2d(c[-1], 2, 3, padding=1)
        self.up = nn.ModuleList()
        self.heads = nn.ModuleList()
        for deep, skip in zip(c[:0:-1], c[-2::-1], strict=True):
            self.up.append(nn.Conv2d(deep + skip + 2, skip, 3, padding=1))
            self.heads.append(nn.Conv2d(skip, 2, 3, padding=1))

    def forward(
        self, frame1: torch.Tensor, frame2: torch.Tensor, every: bool = True
    ) -> list[torch.Tensor]:
        """Flow estimates [B, 2, H, W], coarsest first (upsampled), when ``every``; else the
        full-resolution one alone."""
        x1, x2 = frame1 / 127.5 - 1.0, frame2 / 127.5 - 1.0
        skips = [F.relu(self.stem(torch.cat([x1, x2, x2 - x1], 1)))]
        for layer in self.down:
            skips.append(layer(skips[-1]))
        feat = skips.pop()
        flow = self.head(feat)
        out = []
        for conv, head, skip in zip(self.up, self.heads, skips[::-1], strict=True):
            if every:
                scale = frame1.shape[-1] // flow.shape[-1]
                out.append(F.interpolate(flow, scale_factor=scale, mode="bilinear"))
            flow = F.interpolate(flow, scale_factor=2, mode="bilinear")
            feat = F.interpolate(feat, scale_factor=2, mode="bilinear")
            feat = F.relu(conv(torch.cat([feat, skip, flow], 1)))
            flow = flow + head(feat)
        out.append(flow)
        return out


def make_net(config: FlowNetConfig | None = None) -> nn.Module:
    """The network ``config.arch`` names."""
    config = config or FlowNetConfig()
    return UNetFlow(config) if config.arch == "unet" else FlowNet(config)


class ExportWrapper(nn.Module):
    """The network as exported: (frame1, frame2) -> the last flow estimate."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, frame1: torch.Tensor, frame2: torch.Tensor) -> torch.Tensor:
        return self.net(frame1, frame2, every=False)[-1]


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
