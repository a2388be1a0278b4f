"""DenseMapNet (Atienza, 2018), after Sheng029's Keras re-implementation for US3D (max_disp 64).

Pipeline (every convolution Keras 'same', stride 1):
  left  → 5×5 conv (16) ─────────────────────────── max-pool 8 → x
  left  → 5×5 conv (1, dilation 2) ───────────────────────────────────────────── skip (full res)
  [left | right] → 5×5 conv (32) → max-pool 8 → BN → ReLU → x8
  correspondence: four parallel 5×5 convs (32, dilation 1…4) of x8, stacked [a4, a3, a2, a1, x8]
  dense disparity net (4 layers, DenseNet-style): x ← [x | y]; y ← BN-ReLU-1×1(64)-BN-ReLU-5×5(16, dil i)
  [x | y] → BN → ReLU → 1×1 conv (32) → nearest up-sampling ×8 → [· | skip]
  → BN → ReLU → 5×5 conv (16) → [· | ·] → BN → ReLU → 9×9 transposed conv (1) = disparity.

The disparity is regressed directly (linear output, no cost volume, no candidates), in full-resolution
pixels with the project's sign (the released weights were trained on US3D with x_right = x_left − d).
Nothing bounds it, so ``disp_range`` cannot change the design: it is mapped onto the range the weights
saw, [-64, 64) centred on 0, by shifting the right view by the range's centre ``c`` (its columns move
by c, the band-mean fill enters at the border) and adding ``c`` back; ``(-64, 64)`` (c = 0) is exactly
the authors' network. Inputs of any H×W are padded (replicate) to multiples of 8 and cropped back.
Dropout (0.2) acts in training only, as in Keras; batch norm keeps Keras' eps 1e-3 and, by default,
its momentum (0.99, PyTorch's ``bn_momentum=0.01``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.adapter import shift_columns
from rsadapt.nn import check_disp_range, crop_to, pad_to_divisor
from rsadapt.nn.keras import KerasGroup
from rsadapt.nn.tf_ops import Conv2dSame, ConvTranspose2dSame, batch_norm, upsample_nearest

from . import CAPABILITIES
from .blocks import Correspondence, DenseDisparity

DIVISOR = CAPABILITIES.divisor
KERAS_BN_MOMENTUM = 0.01  # Keras' momentum 0.99 in PyTorch's convention (weight of the new batch)
POOL = 8


class DenseMapNet(nn.Module):
    def __init__(self, disp_range=(-64, 64), in_chans: int = 3, left_width: int = 16, match_width: int = 32,
                 growth: int = 16, bottleneck: int = 64, up_width: int = 32, corr_layers: int = 4,
                 dense_layers: int = 4, dropout: float = 0.2, bn_momentum: float = KERAS_BN_MOMENTUM) -> None:
        super().__init__()
        self.disp_range = check_disp_range(disp_range, "densemapnet: disp_range")
        self.centre = (self.disp_range[0] + self.disp_range[1]) // 2
        self.in_chans = in_chans
        self.corr_layers, self.dense_layers = corr_layers, dense_layers
        # Registered per kind in the order the Keras code creates its layers (conv2d, conv2d_1, …).
        self.left_features = Conv2dSame(in_chans, left_width, 5)
        self.left_skip = Conv2dSame(in_chans, 1, 5, dilation=2)
        self.match = Conv2dSame(2 * in_chans, match_width, 5)
        self.match_norm = batch_norm(match_width)
        self.correspondence = Correspondence(match_width, corr_layers, dropout)
        self.dense = DenseDisparity(left_width, self.correspondence.out_channels, bottleneck, growth,
                                    dense_layers, dropout)
        self.head_norm = batch_norm(self.dense.out_channels)
        self.head = Conv2dSame(self.dense.out_channels, up_width, 1)
        self.refine_norm = batch_norm(up_width + 1)
        self.refine = Conv2dSame(up_width + 1, growth, 5)
        self.out_norm = batch_norm(up_width + 1 + growth)
        self.out = ConvTranspose2dSame(up_width + 1 + growth, 1, 9)
        for m in self.modules():  # Keras' defaults: Glorot-uniform kernels, zero biases
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                m.momentum = bn_momentum

    def keras_layout(self) -> list[KerasGroup]:
        """Every layer of their file is a top-level group with Keras' automatic name; naming them
        all (rather than ``"*"``) makes a file of another network fail on the first missing layer."""
        convs = 3 + self.corr_layers + 2 * self.dense_layers + 2
        norms = 1 + 2 * self.dense_layers + 3

        def names(kind: str, n: int) -> list[str]:
            return [kind] + [f"{kind}_{i}" for i in range(1, n)]

        return [KerasGroup(keras=tuple(names("conv2d", convs) + names("batch_normalization", norms)
                                       + ["conv2d_transpose"]), module="")]

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        _, _, h, w = left.shape
        # x_right = x_left − d and right'(u) = right(u − c): the network sees d − c.
        right = shift_columns(right, -self.centre)
        left, right = pad_to_divisor(left, right, DIVISOR)
        if not self.training and not torch.is_grad_enabled():
            disp = self._infer(left, right)
            disp = crop_to(disp, h, w) + float(self.centre)
            return StereoOutput(disparity=disp, multiscale=[ScalePrediction(disp, 1, "disparity")])
        x = F.max_pool2d(self.left_features(left), POOL)
        skip = self.left_skip(left)
        x8 = F.relu(self.match_norm(F.max_pool2d(self.match(torch.cat([left, right], dim=1)), POOL)))
        x = self.dense(x, self.correspondence(x8))
        x = upsample_nearest(self.head(F.relu(self.head_norm(x))), POOL)
        x = torch.cat([x, skip], dim=1)
        x = torch.cat([x, self.refine(F.relu(self.refine_norm(x)))], dim=1)
        disp = self.out(F.relu(self.out_norm(x)))
        disp = crop_to(disp, h, w) + float(self.centre)
        return StereoOutput(disparity=disp, multiscale=[ScalePrediction(disp, 1, "disparity")])

    def _infer(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """The same network at inference, without its large fresh maps: the full-resolution convs that are
        max-pooled at once run over bands of rows, and the two concatenations are one buffer the layers
        write into. (glibc maps every block above 32 MB anew, and the OS faults in and clears its pages:
        that was half of a 1024² forward on a 2-core CPU.)"""
        x = conv_rows(left, self.left_features, pool=POOL)
        skip = self.left_skip(left)
        x8 = F.relu(self.match_norm(conv_rows(torch.cat([left, right], dim=1), self.match, pool=POOL)))
        x = self.dense(x, self.correspondence(x8))
        low = self.head(F.relu(self.head_norm(x)))
        b, c, h8, w8 = low.shape
        full = torch.empty(b, self.out_norm.num_features, h8 * POOL, w8 * POOL, dtype=low.dtype, device=low.device)
        full[:, :c].view(b, c, h8, POOL, w8, POOL).copy_(low[:, :, :, None, :, None].expand(-1, -1, -1, POOL, -1, POOL))
        full[:, c:c + 1].copy_(skip)
        del skip
        conv_rows(full[:, :c + 1], self.refine, pre=lambda t: F.relu_(_bn_eval(t, self.refine_norm)),
                  out=full[:, c + 1:])
        F.relu_(_bn_eval_(full, self.out_norm))
        return self.out(full)


def _bn_scale_shift(bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return scale.view(1, -1, 1, 1), (bn.bias - bn.running_mean * scale).view(1, -1, 1, 1)


def _bn_eval(x: torch.Tensor, bn: nn.BatchNorm2d) -> torch.Tensor:
    """An eval-mode BatchNorm as its per-channel affine map (a new tensor)."""
    scale, shift = _bn_scale_shift(bn)
    return torch.addcmul(shift, x, scale)


def _bn_eval_(x: torch.Tensor, bn: nn.BatchNorm2d) -> torch.Tensor:
    """:func:`_bn_eval` in place."""
    scale, shift = _bn_scale_shift(bn)
    return x.mul_(scale).add_(shift)


def conv_rows(x: torch.Tensor, conv: nn.Conv2d, pool: int = 1, pre=None, out: torch.Tensor | None = None,
              rows: int = 64) -> torch.Tensor:
    """``max_pool(conv(pre(x)), pool)`` of a stride-1 Keras-'same' conv with a symmetric reach, computed
    over bands of ``rows`` output rows (``rows`` a multiple of ``pool``): each band reads its input rows
    plus the conv's reach (zero rows past the image, as the padding), so no full-size map of the conv
    output (or of ``pre(x)``) is ever allocated. ``out``: where to write (a view is fine)."""
    reach = [(k - 1) * d for k, d in zip(conv.kernel_size, conv.dilation)]
    if any(s != 1 for s in conv.stride) or any(r % 2 for r in reach) or rows % pool:
        raise ValueError("conv_rows: stride-1 convs with an even reach, rows a multiple of pool")
    ph, pw = reach[0] // 2, reach[1] // 2
    b, _, height, width = x.shape
    if out is None:
        out = torch.empty(b, conv.out_channels, height // pool, width // pool, dtype=x.dtype, device=x.device)
    for top in range(0, height, rows):
        bottom = min(top + rows, height)
        lo, hi = max(top - ph, 0), min(bottom + ph, height)
        band = x[:, :, lo:hi]
        if pre is not None:
            band = pre(band)
        band = F.pad(band, (0, 0, ph - (top - lo), ph - (hi - bottom)))
        y = F.conv2d(band, conv.weight, conv.bias, 1, (0, pw), conv.dilation)
        if pool > 1:
            y = F.max_pool2d(y, pool)
        out[:, :, top // pool:bottom // pool] = y
    return out
