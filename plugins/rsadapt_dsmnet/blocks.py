"""Building blocks of DSMNet (He et al., Remote Sensing 2021): residual 2D features at 1/4 and 1/8,
signed difference cost volumes, factorized (or plain) 3D encoder-decoder aggregation, softmax(−cost)
regression, and a dilated residual refinement at 1/2.

Written from the facts of the authors' Keras code (github Sheng029/StereoMatchingRemoteSensing,
``DSMNet/``): layer order, kernels, strides, activations (ReLU in the 2D features, Keras' default
LeakyReLU slope 0.3 in the 3D part and the refinement), no conv biases, BatchNorm with Keras' eps.
Every block registers its weighted modules in the order the Keras code creates its layers, so
:func:`rsadapt.nn.keras.keras_state_dict` pairs them by creation order. Layout B×C×D×H×W.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt.nn.fastpath import BufferPool, ConvBnAct, folded_cached, fused_conv, onednn_inference
from rsadapt.nn.tf_ops import Conv2dSame, Conv3dSame, ConvTranspose3dSame, batch_norm, resize_bilinear

# keras.layers.LeakyReLU() default (tf.keras 2.x): alpha = 0.3.
KERAS_LEAKY_SLOPE = 0.3


def conv_bn(in_ch: int, out_ch: int, kernel, stride: int = 1, dilation: int = 1, act: str | None = "relu"
            ) -> nn.Sequential:
    """Keras ``Sequential([Conv2D(use_bias=False, padding='same'), BatchNormalization(), act])``."""
    layers: list[nn.Module] = [Conv2dSame(in_ch, out_ch, kernel, stride=stride, dilation=dilation, bias=False),
                               batch_norm(out_ch, 2)]
    if act == "relu":
        layers.append(nn.ReLU(inplace=True))
    elif act == "leaky":
        layers.append(nn.LeakyReLU(KERAS_LEAKY_SLOPE, inplace=True))
    return ConvBnAct(*layers)


def _native_3d_path(x: torch.Tensor) -> bool:
    """Whether PyTorch would run a stride-1, ≤3-wide 3D conv of ``x`` in its slow native kernel rather
    than oneDNN (its gate for batch 1: N·C·D·H ≤ 20480)."""
    return x.shape[0] == 1 and x.shape[1] * x.shape[2] * x.shape[3] <= 20480


class PlanarConv3d(Conv3dSame):
    """A stride-1 3D conv (Keras 'same', odd kernel) computed through 2D convs where PyTorch's own 3D
    dispatch is slow: ``(k, 1, 1)`` along D over B×C×D×(H·W) (always: unit kernels never reach oneDNN on
    one thread), and on small batch-1 volumes ``(1, k, k)`` over the B·D planes, ``(k, k, k)`` as k planar
    taps summed over shifted planes. The same sums in another order (float noise apart)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        kd, kh, kw = self.kernel_size
        if (self.stride != (1, 1, 1) or self.dilation != (1, 1, 1) or self.groups != 1
                or any(k % 2 == 0 for k in self.kernel_size)):
            return super().forward(x)
        b, c, d, h, w = x.shape
        if kh == kw == 1:
            out = F.conv2d(x.reshape(b, c, d, h * w), self.weight.squeeze(-1), self.bias, 1, (kd // 2, 0))
            return out.view(b, -1, d, h, w)
        if not _native_3d_path(x):
            return super().forward(x)
        planes = x.transpose(1, 2).reshape(b * d, c, h, w)
        o = self.out_channels
        weight = self.weight.permute(2, 0, 1, 3, 4).reshape(kd * o, c, kh, kw)  # the kd taps as channels
        taps = F.conv2d(planes, weight, None, 1, (kh // 2, kw // 2)).view(b, d, kd, o, h, w)
        pd = kd // 2
        out = taps[:, :, pd].clone()
        for k in range(kd):  # output plane j sums tap k of plane j + k − pd
            s = k - pd
            if s > 0:
                out[:, :d - s] += taps[:, s:, k]
            elif s < 0:
                out[:, -s:] += taps[:, :d + s, k]
        if self.bias is not None:
            out += self.bias.view(1, 1, -1, 1, 1)
        return out.transpose(1, 2)


def conv3d_bn(in_ch: int, out_ch: int, kernel=3, stride: int = 1, transposed: bool = False) -> nn.Sequential:
    """Keras ``Sequential([Conv3D or Conv3DTranspose(use_bias=False, 'same'), BatchNormalization(),
    LeakyReLU()])``."""
    cls = ConvTranspose3dSame if transposed else PlanarConv3d
    return ConvBnAct(cls(in_ch, out_ch, kernel, stride=stride, bias=False), batch_norm(out_ch, 3),
                     nn.LeakyReLU(KERAS_LEAKY_SLOPE, inplace=True))


class FactorizedConv3d(nn.Sequential):
    """``Sequential(conv (3,1,1), conv (1,3,3), BN, LeakyReLU)``; at inference the first conv and the
    second with BN folded and the activation fused run as two oneDNN primitives on channels-last volumes
    (:mod:`rsadapt.nn.fastpath`), elsewhere the layers in turn."""

    def forward(self, x: torch.Tensor, consume: bool = False, pool: BufferPool | None = None) -> torch.Tensor:
        """``consume``: ``x`` is not needed afterwards, so at inference the output may take its buffer;
        ``pool``: where the intermediate volume finds a buffer to reuse (see :class:`rsadapt.nn.fastpath.BufferPool`)."""
        conv_d, conv_hw, bn, act = self
        if bn.training or not onednn_inference(x):
            return act(bn(conv_hw(conv_d(x))))
        weight, bias = folded_cached(self, conv_hw.weight, bn, 0, memory_format=torch.channels_last_3d)
        shape = (x.shape[0], conv_d.out_channels, *x.shape[2:])
        mid = pool.zeros(shape, x) if pool is not None else None
        y = fused_conv(x, conv_d, conv_d.weight, None, None, 0.0, add=mid, add_inplace=mid is not None)
        into = None
        if consume and pool is not None and x.shape[1] == conv_hw.out_channels and pool.worth(x) \
                and x.is_contiguous(memory_format=torch.channels_last_3d):
            into = x.zero_()
        return fused_conv(y, conv_hw, weight, bias, "leaky", float(act.negative_slope), add=into,
                          add_inplace=into is not None)


def factorized_conv3d(in_ch: int, out_ch: int) -> nn.Sequential:
    """A 3×3×3 conv factorized as (3,1,1) along D then (1,3,3) in H×W, one BN and LeakyReLU after both."""
    return FactorizedConv3d(PlanarConv3d(in_ch, out_ch, (3, 1, 1), bias=False),
                            PlanarConv3d(out_ch, out_ch, (1, 3, 3), bias=False),
                            batch_norm(out_ch, 3), nn.LeakyReLU(KERAS_LEAKY_SLOPE, inplace=True))


class ResBlock(nn.Module):
    """conv-BN-ReLU, conv-BN, + input, ReLU (3×3, stride 1)."""

    def __init__(self, channels: int, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = conv_bn(channels, channels, 3, dilation=dilation, act="relu")
        self.conv2 = conv_bn(channels, channels, 3, dilation=dilation, act=None)

    def forward(self, x: torch.Tensor, pool: BufferPool | None = None, consume: bool = False) -> torch.Tensor:
        """At inference, ``pool``: the first conv's output goes to a reused buffer of the pool;
        ``consume`` (with a pool): ``x`` is the caller's last use of its map, so the output is summed
        into ``x``'s buffer."""
        if not self.conv2[1].training and onednn_inference(x):  # the sum and the ReLU fused into conv2
            conv, bn = self.conv2[0], self.conv2[1]
            weight, bias = folded_cached(self.conv2, conv.weight, bn, 0, memory_format=torch.channels_last)
            mid = pool.zeros(x.shape, x) if pool is not None else None
            inner = self.conv1(x, add=mid, add_inplace=True) if mid is not None else self.conv1(x)
            return fused_conv(inner, conv, weight, bias, "relu", 0.0, add=x,
                              add_inplace=consume and pool is not None and pool.worth(x))
        return torch.relu(self.conv2(self.conv1(x)) + x)


class ResBlocks(nn.Sequential):
    """Residual blocks in a row; at inference they share one :class:`BufferPool`, and each block after
    the first writes into its input, the previous block's own map (state_dict keys as ``nn.Sequential``'s)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            for block in self:
                x = block(x)
            return x
        pool = BufferPool()
        for i, block in enumerate(self):  # the first block's input is the caller's: never written
            x = block(x, pool=pool, consume=i > 0)
        return x


def res_blocks(channels: int, count: int) -> nn.Sequential:
    return ResBlocks(*[ResBlock(channels) for _ in range(count)])


class FeatureExtractor(nn.Module):
    """Shared trunk (two 5×5 stride-2 convs, residual blocks) at 1/4, then a 1/4 branch (``high``) and a
    1/8 branch (``low``, one more stride-2 conv), each ending in a plain 3×3 conv to ``filters``
    channels (no BN, no activation). ``branches`` picks which are built: the authors' ablations keep
    one of them (``HighScaleFeatureExtractor`` / ``LowScaleFeatureExtractor``)."""

    def __init__(self, in_chans: int, filters: int, branches: Sequence[str] = ("high", "low"),
                 blocks: Sequence[int] = (6, 4, 4)) -> None:
        super().__init__()
        wide = 2 * filters
        self.branches = tuple(branches)
        self.stem = nn.Sequential(conv_bn(in_chans, wide, 5, stride=2), conv_bn(wide, wide, 5, stride=2),
                                  res_blocks(wide, blocks[0]))
        if "high" in self.branches:
            self.high = nn.Sequential(conv_bn(wide, wide, 3), res_blocks(wide, blocks[1]),
                                      Conv2dSame(wide, filters, 3, bias=False))
        if "low" in self.branches:
            self.low = nn.Sequential(conv_bn(wide, wide, 3, stride=2), res_blocks(wide, blocks[2]),
                                     Conv2dSame(wide, filters, 3, bias=False))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.stem(x)
        return {name: getattr(self, name)(x) for name in self.branches}


class FactorizedAggregation(nn.Module):
    """3D encoder-decoder over the cost volume: two stride-2 levels of factorized convs, transposed
    convs back up with skip additions, a final plain 3×3×3 conv (no BN, no activation)."""

    def __init__(self, in_ch: int, filters: int) -> None:
        super().__init__()
        f1, f2, f4 = filters, 2 * filters, 4 * filters
        self.conv1 = conv3d_bn(in_ch, f1)
        self.conv2 = factorized_conv3d(f1, f1)
        self.conv3 = factorized_conv3d(f1, f1)
        self.conv4 = conv3d_bn(f1, f2, stride=2)
        self.conv5 = factorized_conv3d(f2, f2)
        self.conv6 = factorized_conv3d(f2, f2)
        self.conv7 = conv3d_bn(f2, f4, stride=2)
        self.conv8 = factorized_conv3d(f4, f4)
        self.conv9 = factorized_conv3d(f4, f4)
        self.conv10 = conv3d_bn(f4, f2, stride=2, transposed=True)
        self.conv11 = factorized_conv3d(f2, f2)
        self.conv12 = conv3d_bn(f2, f1, stride=2, transposed=True)
        self.conv13 = factorized_conv3d(f1, f1)
        self.conv14 = PlanarConv3d(f1, f1, 3, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            x1 = self.conv3(self.conv2(self.conv1(x)))
            x2 = self.conv6(self.conv5(self.conv4(x1)))
            x3 = self.conv9(self.conv8(self.conv7(x2)))
            x4 = self.conv11(self.conv10(x3) + x2)
            x5 = self.conv13(self.conv12(x4) + x1)
            return self.conv14(x5)
        # inference: the skips summed in place (no third volume per level), and each factorized conv's
        # intermediate and output volumes in reused buffers (BufferPool)
        pool = BufferPool()
        x1 = self.conv3(self.conv2(self.conv1(x), consume=True, pool=pool), consume=True, pool=pool)
        x2 = self.conv6(self.conv5(self.conv4(x1), consume=True, pool=pool), consume=True, pool=pool)
        x3 = self.conv9(self.conv8(self.conv7(x2), consume=True, pool=pool), consume=True, pool=pool)
        x4 = self.conv11(self.conv10(x3).add_(x2), consume=True, pool=pool)
        x5 = self.conv13(self.conv12(x4).add_(x1), consume=True, pool=pool)
        return self.conv14(x5)


class PlainAggregation(nn.Module):
    """The authors' ablation: seven 3×3×3 conv-BN-LeakyReLU at full volume resolution, then a plain conv."""

    def __init__(self, in_ch: int, filters: int) -> None:
        super().__init__()
        widths = (filters, filters, 2 * filters, 2 * filters, 4 * filters, 4 * filters, 2 * filters)
        layers, prev = [], in_ch
        for width in widths:
            layers.append(conv3d_bn(prev, width))
            prev = width
        layers.append(PlanarConv3d(prev, filters, 3, bias=False))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class DisparityRegression(nn.Module):
    """1×1×1 conv to one cost per candidate, softmax(−cost) over D, expectation of the candidates
    ``dmin … dmax − 1`` (in this scale's pixels)."""

    def __init__(self, channels: int, dmin: int, dmax: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, 1, 1, bias=False)
        self.register_buffer("candidates", torch.arange(dmin, dmax, dtype=torch.float32).view(1, -1, 1, 1),
                             persistent=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        b, c, d, h, w = volume.shape
        if volume.is_contiguous(memory_format=torch.channels_last_3d):  # the fast path's volumes: C last
            cost = volume.permute(0, 2, 3, 4, 1) @ self.conv.weight.view(c)
        else:  # the 1×1×1 conv as a 1×1 2D one (PyTorch's 3D path is slow for it)
            cost = F.conv2d(volume.reshape(b, c, d, h * w), self.conv.weight.view(1, c, 1, 1)).view(b, d, h, w)
        prob = torch.softmax(-cost, dim=1)
        return (prob * self.candidates).sum(dim=1, keepdim=True)  # B×1×H×W


class Refinement(nn.Module):
    """Residual refinement at 1/2: shallow features of the left image (5×5 stride 2, 3×3, 1×1 to 3),
    the coarse disparity resized there (values rescaled to 1/2-scale pixels), concatenated, six 3×3
    convs (dilations 1, 1, 2, 4, 1, then a plain one to 1 channel) give the residual."""

    def __init__(self, in_chans: int, filters: int) -> None:
        super().__init__()
        self.conv0_1 = conv_bn(in_chans, filters, 5, stride=2, act="leaky")
        self.conv0_2 = conv_bn(filters, filters, 3, act="leaky")
        self.conv0_3 = nn.Conv2d(filters, 3, 1, bias=False)
        self.residual = nn.Sequential(
            conv_bn(4, filters, 3, act="leaky"), conv_bn(filters, filters, 3, act="leaky"),
            conv_bn(filters, filters, 3, dilation=2, act="leaky"), conv_bn(filters, filters, 3, dilation=4, act="leaky"),
            conv_bn(filters, filters, 3, act="leaky"), Conv2dSame(filters, 1, 3, bias=False))

    def forward(self, disparity: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        """``disparity`` in its own scale's pixels → refined disparity at 1/2, in 1/2-scale pixels."""
        features = self.conv0_3(self.conv0_2(self.conv0_1(left)))
        factor = features.shape[-2] / disparity.shape[-2]  # as the authors: the ratio of the heights
        disparity = resize_bilinear(disparity, tuple(features.shape[-2:])) * factor
        return disparity + self.residual(torch.cat([disparity, features], dim=1))
