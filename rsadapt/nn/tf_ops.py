"""TensorFlow/Keras semantics where PyTorch differs, for ports of Keras networks.

- ``padding='same'`` pads ``total = max((ceil(n/s) − 1)·s + (k − 1)·d + 1 − n, 0)`` with ``total // 2``
  before and the rest after: with stride 2 and an even size that is *more at the bottom/right*, which no
  symmetric ``padding=`` of ``nn.Conv2d`` gives. :class:`Conv2dSame` / :class:`Conv3dSame` pad that way.
- ``Conv2DTranspose`` / ``Conv3DTranspose`` with ``'same'`` give ``n·s`` outputs and crop the full
  transposed result by ``max(k − s, 0) // 2`` at the start (PyTorch's ``padding``/``output_padding`` crop
  the other end for odd ``k − s``): :class:`ConvTranspose2dSame` / :class:`ConvTranspose3dSame`.
- ``tf.image.resize(..., 'bilinear')`` (TF 2: half-pixel centres, no antialias) is
  ``F.interpolate(mode='bilinear', align_corners=False)``: :func:`resize_bilinear`.
- ``UpSampling2D/3D`` (nearest, integer factors) repeats values: :func:`upsample_nearest`.
- ``BatchNormalization`` defaults to ``epsilon=1e-3`` (PyTorch 1e-5): :data:`KERAS_BN_EPS`.

The modules keep PyTorch's parameter names (``weight``, ``bias``), so their state_dicts are ordinary and
:mod:`rsadapt.nn.keras` maps Keras kernels onto them like onto any ``nn.Conv*``.
"""
from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn

KERAS_BN_EPS = 1e-3


def same_padding(size: int, kernel: int, stride: int = 1, dilation: int = 1) -> tuple[int, int]:
    """TensorFlow's ``'same'`` padding (before, after) of one axis."""
    out = math.ceil(size / stride)
    total = max((out - 1) * stride + (kernel - 1) * dilation + 1 - size, 0)
    return total // 2, total - total // 2


def pad_same(x: torch.Tensor, kernel, stride, dilation) -> torch.Tensor:
    """Pad the trailing ``len(kernel)`` axes of ``x`` as TensorFlow's ``'same'`` does (zeros)."""
    pads: list[int] = []
    for axis, (k, s, d) in enumerate(zip(kernel, stride, dilation)):
        size = x.shape[x.dim() - len(kernel) + axis]
        pads = list(same_padding(size, k, s, d)) + pads  # F.pad lists the last axis first
    if not any(pads):
        return x
    return F.pad(x, pads)


def _conv_same(conv, x: torch.Tensor, op) -> torch.Tensor:
    """``op`` (F.conv2d / F.conv3d) with ``conv``'s weights and TF 'same' padding: symmetric padding inside
    the op when TF's is symmetric (stride 1, even reach: no padded copy), else an explicit pad first."""
    reach = [(k - 1) * d for k, d in zip(conv.kernel_size, conv.dilation)]
    if all(s == 1 for s in conv.stride) and all(r % 2 == 0 for r in reach):
        return op(x, conv.weight, conv.bias, 1, tuple(r // 2 for r in reach), conv.dilation, conv.groups)
    return op(pad_same(x, conv.kernel_size, conv.stride, conv.dilation), conv.weight, conv.bias, conv.stride, 0,
              conv.dilation, conv.groups)


class Conv2dSame(nn.Conv2d):
    """``nn.Conv2d`` with Keras ``padding='same'`` (any stride, dilation)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, dilation=1, bias: bool = True,
                 groups: int = 1) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, dilation=dilation,
                         bias=bias, groups=groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _conv_same(self, x, F.conv2d)


class Conv3dSame(nn.Conv3d):
    """``nn.Conv3d`` with Keras ``padding='same'`` (any stride, dilation)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, dilation=1, bias: bool = True,
                 groups: int = 1) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, dilation=dilation,
                         bias=bias, groups=groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _conv_same(self, x, F.conv3d)


def _transpose_same(full: torch.Tensor, x: torch.Tensor, kernel, stride) -> torch.Tensor:
    """Crop a full (padding-0) transposed conv output to Keras ``'same'``: ``n·s`` values per axis,
    starting ``max(k − s, 0) // 2`` in."""
    nd = len(kernel)
    index = [slice(None)] * (full.dim() - nd)
    for axis, (k, s) in enumerate(zip(kernel, stride)):
        n = x.shape[x.dim() - nd + axis]
        start = max(k - s, 0) // 2
        index.append(slice(start, start + n * s))
    out = full[tuple(index)]
    short = [n * s - out.shape[out.dim() - nd + a] for a, (n, s) in
             enumerate(zip(x.shape[x.dim() - nd:], stride))]
    if any(short):  # kernel smaller than the stride: Keras fills the gap with zeros (plus the bias)
        raise NotImplementedError("Keras 'same' transposed convolution with kernel < stride")
    return out


class ConvTranspose2dSame(nn.ConvTranspose2d):
    """``nn.ConvTranspose2d`` with Keras ``Conv2DTranspose(padding='same')`` output size and alignment."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        full = F.conv_transpose2d(x, self.weight, self.bias, self.stride, 0)
        return _transpose_same(full, x, self.kernel_size, self.stride)


class ConvTranspose3dSame(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` with Keras ``Conv3DTranspose(padding='same')`` output size and alignment."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        full = F.conv_transpose3d(x, self.weight, self.bias, self.stride, 0)
        return _transpose_same(full, x, self.kernel_size, self.stride)


def batch_norm(channels: int, dims: int = 2) -> nn.Module:
    """A BatchNorm with Keras' defaults (eps 1e-3; Keras momentum 0.99 is PyTorch's 0.01)."""
    cls = {1: nn.BatchNorm1d, 2: nn.BatchNorm2d, 3: nn.BatchNorm3d}[dims]
    return cls(channels, eps=KERAS_BN_EPS, momentum=0.01)


def resize_bilinear(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``tf.image.resize(x, size, 'bilinear')`` of TF 2 (half-pixel centres, no antialias)."""
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


def upsample_nearest(x: torch.Tensor, factor: int | tuple[int, ...]) -> torch.Tensor:
    """``UpSampling2D`` / ``UpSampling3D`` (nearest): every value repeated ``factor`` times per axis."""
    nd = x.dim() - 2
    factors = (factor,) * nd if isinstance(factor, int) else tuple(factor)
    for axis, f in enumerate(factors):
        if f != 1:
            x = x.repeat_interleave(f, dim=2 + axis)
    return x


def add_upsampled_nearest(x: torch.Tensor, low: torch.Tensor, factor: int) -> torch.Tensor:
    """``x + upsample_nearest(low, factor)``. With autograd off, ``x`` (which the caller owns) takes the sum
    in place, one strided add per phase of the repetition, without the repeated copy of ``low``."""
    if torch.is_grad_enabled():
        return x + upsample_nearest(low, factor)
    nd = x.dim() - 2
    for phase in itertools.product(range(factor), repeat=nd):
        x[(slice(None), slice(None)) + tuple(slice(p, None, factor) for p in phase)] += low
    return x
