"""Image encoder/decoder (DreamerV2 conv stack), pixel pre-processing, image likelihood, MLP."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from drp_models.config import ImageConfig
from drp_models.runtime.device import compute_dtype, computes_in_cpu_bf16, no_autocast
from drp_models.squared_error import squared_error_sum

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# Table 5 "Image preprocess": x / PIXEL_SCALE - PIXEL_SHIFT maps uint8 [0, 255] to [-0.5, 0.5]
PIXEL_SCALE, PIXEL_SHIFT = 255.0, 0.5


def preprocess(pixels: Tensor) -> Tensor:
    """Table 5 "Image preprocess": linearly rescale uint8 [0, 255] to float [-0.5, 0.5]."""
    if pixels.dtype != torch.uint8:
        raise ValueError(f"preprocess expects uint8 pixels, got {pixels.dtype}")
    return pixels.float().div_(PIXEL_SCALE).sub_(PIXEL_SHIFT)  # in place: one new tensor


def postprocess(image: Tensor) -> Tensor:
    """Inverse of :func:`preprocess` for display: float [-0.5, 0.5] -> uint8 [0, 255] (clipped)."""
    image = (image.detach().float() + PIXEL_SHIFT).clamp(0.0, 1.0)
    return (image * PIXEL_SCALE).round().to(torch.uint8)


def _as_float_image(pixels: Tensor) -> Tensor:
    return preprocess(pixels) if pixels.dtype == torch.uint8 else pixels.float()


def image_nll(mean: Tensor, target: Tensor) -> Tensor:
    """-ln p(o | z) under a unit-variance Gaussian: summed over pixels, mean over leading dims.

    ``mean`` is [..., H, W, C] in the [-0.5, 0.5] scale; ``target`` is the same shape, uint8
    (pre-processed here) or float already in that scale.
    """
    target = _as_float_image(target)
    if mean.shape != target.shape:
        raise ValueError(f"image_nll: mean {tuple(mean.shape)} != target {tuple(target.shape)}")
    if mean.dim() < 3:
        raise ValueError(f"image_nll expects [..., H, W, C], got {tuple(mean.shape)}")
    # sum over pixels of 0.5 (mean - target)^2 + ln sqrt(2 pi), averaged over the leading dims
    frames = math.prod(mean.shape[:-3])
    squared = squared_error_sum(mean, target)
    return 0.5 * squared / frames + _HALF_LOG_2PI * math.prod(mean.shape[-3:])


class MLP(nn.Module):
    """MLP: ``layers`` x (Linear, LayerNorm if ``norm``, act) of width ``hidden``, then Linear."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: int,
        layers: int,
        act: type[nn.Module] = nn.ELU,
        norm: bool = True,
    ) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        width = in_dim
        for _ in range(layers):
            mods.append(nn.Linear(width, hidden, bias=not norm))
            if norm:
                mods.append(nn.LayerNorm(hidden))
            mods.append(act())
            width = hidden
        mods.append(nn.Linear(width, out_dim))
        self.net = nn.Sequential(*mods)
        self.in_dim, self.out_dim = in_dim, out_dim

    def forward(self, x: Tensor) -> Tensor:
        """Apply the MLP to the last axis."""
        return self.net(x)


class ConvEncoder(nn.Module):
    """DreamerV2 image encoder: four 4x4 stride-2 convs, widths depth * (1, 2, 4, 8), ELU.

    64 x 64 input gives a 2 x 2 x 8*depth map, flattened to ``embed_dim = 32 * depth``.
    """

    def __init__(self, cfg: ImageConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.cnn_depth
        widths = [cfg.channels, d, 2 * d, 4 * d, 8 * d]
        mods: list[nn.Module] = []
        for cin, cout in zip(widths[:-1], widths[1:], strict=True):
            mods += [nn.Conv2d(cin, cout, kernel_size=4, stride=2), nn.ELU()]
        self.net = nn.Sequential(*mods)
        self.embed_dim = 8 * d * 2 * 2

    def forward(self, pixels: Tensor) -> Tensor:
        """``pixels`` [..., H, W, C] uint8 (pre-processed here) or float in [-0.5, 0.5]."""
        s, c = self.cfg.image_size, self.cfg.channels
        if pixels.dim() < 3 or tuple(pixels.shape[-3:]) != (s, s, c):
            raise ValueError(f"ConvEncoder expects [..., {s}, {s}, {c}], got {tuple(pixels.shape)}")
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, s, s, c).permute(0, 3, 1, 2)
        first, last = self.net[0], self.net[-2]
        if pixels.dtype == torch.uint8:
            # the preprocessing (x / 255 - 0.5) folded into the first conv, which has no
            # padding: conv(x / 255 - 0.5; W, b) = conv(x; W / 255, b - 0.5 sum W), the same
            # map without a float32 copy of the frames (0..255 are exact in bf16 and fp16)
            dtype = compute_dtype(x.device, first.weight.dtype)
            x = x.to(dtype, memory_format=torch.channels_last)
            weight = first.weight / PIXEL_SCALE
            bias = first.bias - PIXEL_SHIFT * first.weight.sum((1, 2, 3))
            x = nn.functional.conv2d(x, weight, bias, first.stride)
        else:
            x = first(x.float().contiguous(memory_format=torch.channels_last))
        x = self.net[1:-2](x)
        y = self.net[-1](_conv_by_patches(x, last))  # [N, positions, channels]
        return y.transpose(1, 2).reshape(*lead, self.embed_dim)  # flattened as (C, H, W)


def _conv_by_patches(x: Tensor, conv: nn.Conv2d) -> Tensor:
    """``conv`` (no padding, no dilation) of x [N, C, H, W] as one matrix product over its
    input patches: [N, H_out * W_out, C_out], positions in row-major order.

    For the encoder's last layer (a 2 x 2 output) this is the same map as the convolution,
    faster with its backward on CPU than the library's kernel (docs/speed.md)."""
    (kh, kw), (sh, sw) = conv.kernel_size, conv.stride
    h_out = (x.shape[2] - kh) // sh + 1
    w_out = (x.shape[3] - kw) // sw + 1
    xh = x.permute(0, 2, 3, 1)  # [N, H, W, C]: a view of a channels-last map
    patches = torch.stack([xh[:, i * sh:i * sh + kh, j * sw:j * sw + kw]
                           for i in range(h_out) for j in range(w_out)], 1)
    weight = conv.weight.permute(0, 2, 3, 1).reshape(conv.out_channels, -1)  # (kh, kw, C)
    return nn.functional.linear(patches.flatten(2), weight, conv.bias)


def conv_transpose_by_phases(x: Tensor, conv: nn.ConvTranspose2d) -> Tensor:
    """``conv`` (stride 2, an even square kernel, equal padding on both axes) of x [N, C, H, W]
    as one stride-1 convolution for its four output phases: [N, C_out, H_out, W_out] in
    channels-last layout.

    Output pixel (2m + py, 2n + px) of the unpadded transposed convolution is the sum over
    a, b < k / 2 of x[m - a, n - b] times the tap (2a + py, 2b + px); so one convolution of x,
    padded by k / 2 - 1, with the taps of the four phases (flipped) as 4 * C_out output channels,
    interleaved after. The same map; on CPU in bf16, where the library's stride-2 transposed
    kernels are slow at wide outputs and few channels, faster with its backward at the layers it
    is used for (in float32 slower at most of them: docs/speed.md); the padding is cropped off
    the interleaved map."""
    (k, kw), (s, sw), (p, pw) = conv.kernel_size, conv.stride, conv.padding
    if (s, sw) != (2, 2) or k != kw or k % 2 or p != pw or conv.groups != 1 \
            or conv.dilation != (1, 1) or conv.output_padding != (0, 0):
        raise ValueError(f"conv_transpose_by_phases takes stride 2, an even square kernel and "
                         f"equal padding, got {conv}")
    cin, cout, j = conv.in_channels, conv.out_channels, k // 2
    taps = conv.weight.reshape(cin, cout, j, 2, j, 2).flip(2, 4)  # [cin, cout, a, py, b, px]
    weight = taps.permute(3, 5, 1, 0, 2, 4).reshape(4 * cout, cin, j, j)  # (py, px, cout)
    bias = None if conv.bias is None else conv.bias.repeat(4)
    # F.pad, not the convolution's own padding: the CPU kernel's padded form is slower here
    y = nn.functional.conv2d(nn.functional.pad(x, (j - 1,) * 4), weight, bias)
    n, _, m, m2 = y.shape
    y = y.permute(0, 2, 3, 1).reshape(n, m, m2, 2, 2, cout).transpose(2, 3)
    y = y.reshape(n, 2 * m, 2 * m2, cout)[:, p:2 * m - p, p:2 * m2 - p]
    return y.permute(0, 3, 1, 2)


class ConvDecoder(nn.Module):
    """DreamerV2 image decoder: Linear to 32*depth, then 5-5-6-6 transposed convs to 64 x 64.

    Returns the mean image [..., H, W, C] in the [-0.5, 0.5] scale (no output squashing).
    """

    def __init__(self, feature_dim: int, cfg: ImageConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.cnn_depth
        self.feature_dim = feature_dim
        self.linear = nn.Linear(feature_dim, 32 * d)
        self.net = nn.Sequential(
            nn.ConvTranspose2d(32 * d, 4 * d, kernel_size=5, stride=2),
            nn.ELU(),
            nn.ConvTranspose2d(4 * d, 2 * d, kernel_size=5, stride=2),
            nn.ELU(),
            nn.ConvTranspose2d(2 * d, d, kernel_size=6, stride=2),
            nn.ELU(),
            nn.ConvTranspose2d(d, cfg.channels, kernel_size=6, stride=2),
        )

    def _check(self, feat: Tensor) -> None:
        if feat.shape[-1] != self.feature_dim:
            raise ValueError(
                f"ConvDecoder expects [..., {self.feature_dim}], got {tuple(feat.shape)}"
            )

    def reference(self, feat: Tensor) -> Tensor:
        """The decoder as the paper's stack states it: the Linear, then the transposed convs
        on its output as a 1 x 1 map. The same function as :meth:`forward`, which computes it
        in the forms that run faster (tests/test_fast_paths.py holds them to this one)."""
        self._check(feat)
        x = self.linear(feat.reshape(-1, self.feature_dim))
        x = self.net(x.reshape(x.shape[0], -1, 1, 1)).permute(0, 2, 3, 1)
        s, c = self.cfg.image_size, self.cfg.channels
        return x.reshape(*feat.shape[:-1], s, s, c)

    def forward(self, feat: Tensor) -> Tensor:
        """``feat`` [..., feature_dim] -> mean image [..., H, W, C]: :meth:`reference` with
        the first transposed conv as a matrix product, channels-last maps and, under CPU bf16,
        the second layer in float32 and the last by phases."""
        self._check(feat)
        lead = feat.shape[:-1]
        x = self.linear(feat.reshape(-1, self.feature_dim))
        # The first transposed conv reads a 1 x 1 map: it is a matrix product with its weight
        # (the same function as the conv, faster on CPU than the conv kernel: docs/speed.md).
        first = self.net[0]
        cout, k = first.out_channels, first.kernel_size[0]
        x = x @ first.weight.reshape(x.shape[-1], cout * k * k)
        x = (x.reshape(-1, cout, k, k) + first.bias[:, None, None])
        x = x.contiguous(memory_format=torch.channels_last)  # faster transposed convs on CPU
        x = self.net[1](x)
        cpu_bf16 = computes_in_cpu_bf16(x)
        if cpu_bf16:
            # the second transposed conv (5 x 5 input) in float32: the CPU kernel's bf16 form
            # is slower with its backward at this shape (the others gain; docs/speed.md)
            with no_autocast(x.device):
                x = self.net[2](x.float())
        else:
            x = self.net[2](x)
        x = self.net[3:-1](x)
        last = self.net[-1]
        x = conv_transpose_by_phases(x, last) if cpu_bf16 else last(x)
        x = x.permute(0, 2, 3, 1)
        s, c = self.cfg.image_size, self.cfg.channels
        return x.reshape(*lead, s, s, c)
