"""CFNet building blocks: 2D feature network, 3D hourglasses and classification heads.

Module names and nesting follow the authors' state_dict (``cfnet_state_dict_shapes.json``) so their
checkpoints load strictly: a ``Sequential`` index in a key (``conv1.0.0``) is a position here too.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rsadapt.nn import single_output_conv3d
from rsadapt.nn.fastpath import (conv_add, conv_transpose_pointwise, folded_cached, mkldnn_conv,
                                  onednn_enabled as _onednn)


def conv3d(x: torch.Tensor, weight: torch.Tensor, bias, stride, padding, add: torch.Tensor | None = None) -> torch.Tensor:
    """3D convolution (+ ``add``, a residual of the output's shape) that always takes oneDNN on CPU
    float32, on channels-last volumes: PyTorch's backend heuristic sends batch-1 volumes with
    N·C·D·H ≤ 20480 to its native kernel (4–40× slower for CFNet's cost volumes), and oneDNN runs
    these small-channel volumes faster channels-last (NDHWC) than NCDHW. The output stays
    channels-last, so a chain of convs converts the layout once. At inference the residual sum is
    oneDNN's post-op (the same sum, one pass fewer), and a one-output head (the classifiers) runs as
    a 2D conv per candidate plane, 2.5–3× faster than oneDNN's 3D kernel for one output channel."""
    if _onednn(x):
        cl = torch.channels_last_3d
        x = x.contiguous(memory_format=cl)
        if not torch.is_grad_enabled():
            if weight.shape[0] == 1 and add is None and tuple(stride) == (1, 1, 1):
                return single_output_conv3d(x, weight, bias, padding)
            if add is not None:
                return conv_add(x, add, weight, bias, padding, stride, [1, 1, 1], 1)
        out = mkldnn_conv(x, weight, bias, padding, stride, [1, 1, 1], 1)
    else:
        out = F.conv3d(x, weight, bias, stride, padding)
    return out if add is None else out + add


def conv_transpose3d(x: torch.Tensor, weight: torch.Tensor, bias, stride, padding, output_padding) -> torch.Tensor:
    """Transposed 3D convolution; at inference on CPU through oneDNN (PyTorch's own path for these
    shapes is its slow reference kernel). oneDNN's op has no autograd, so training keeps PyTorch's."""
    if _onednn(x) and not torch.is_grad_enabled():
        return conv_transpose_pointwise(x, weight, bias, padding, output_padding, stride, [1, 1, 1], 1)
    return F.conv_transpose3d(x, weight, bias, stride, padding, output_padding)


_CHUNK_PER_THREAD = 1 << 17  # elements per thread and Mish pass: the exponential and the cheap passes stay in L2


def _flat(x: torch.Tensor):
    """1-D view of a dense tensor in its memory order (contiguous or channels-last), else None."""
    if x.is_contiguous():
        return x.view(-1)
    for fmt, perm in ((torch.channels_last, (0, 2, 3, 1)), (torch.channels_last_3d, (0, 2, 3, 4, 1))):
        if x.dim() == len(perm) and x.is_contiguous(memory_format=fmt):
            return x.permute(perm).reshape(-1)
    return None


def mish(x: torch.Tensor, inplace: bool = False, add: torch.Tensor | None = None) -> torch.Tensor:
    """Mish, x·tanh(softplus(x)), of ``x`` (+ ``add`` when given: the residual sum is formed inside
    the same passes). Without autograd it is computed as x − 2x / ((1 + eˣ)² + 1): one exponential
    and three cheap passes, equal to ``F.mish`` within 2e-6 absolute; eˣ overflowing gives x exactly.
    The passes run over cache-sized chunks (128 K elements per thread) with one small scratch buffer
    instead of a full-size temporary: 2–3× faster than whole-tensor passes (which stream every pass
    through memory) and than ``F.mish`` (whose log1p and tanh dominate), faster than ``torch.compile`` of the
    formula (1.5×, and no compile time; ``benchmarks/bench_mish.py``), the same numbers. Chunks much
    smaller than that lose with several threads: each pass is a parallel region whose join then costs
    more than the cache saves, worst on a busy machine. ``inplace`` (and ``add``) overwrite ``x``."""
    if torch.is_grad_enabled() and (x.requires_grad or (add is not None and add.requires_grad)):
        if add is not None:
            x = x + add
        return F.mish(x, inplace=inplace)
    out = x if inplace or add is not None else torch.empty_like(x)
    flat_x, flat_out = _flat(x), _flat(out)
    flat_add = None if add is None else _flat(add) if add.stride() == x.stride() else None
    if flat_x is None or out.stride() != x.stride() or (add is not None and flat_add is None):
        if add is not None:
            x = x.add_(add)
        t = torch.exp(x)
        t.add_(1).square_().add_(1)
        return torch.addcdiv(x, x, t, value=-2, out=out)
    chunk = _CHUNK_PER_THREAD * max(1, torch.get_num_threads())
    scratch = x.new_empty(min(chunk, flat_x.numel()))
    for start in range(0, flat_x.numel(), chunk):
        part = flat_x[start:start + chunk]
        if flat_add is not None:
            part.add_(flat_add[start:start + chunk])
        t = torch.exp(part, out=scratch[:part.numel()])
        t.add_(1).square_().add_(1)
        torch.addcdiv(part, part, t, value=-2, out=flat_out[start:start + chunk])
    return out


class Mish(nn.Module):
    """In-place Mish with the fast inference path of :func:`mish` (no parameters)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x, inplace=True)


class Conv3d(nn.Conv3d):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return conv3d(x, self.weight, self.bias, self.stride, self.padding)


class ConvBN2d(nn.Sequential):
    """``Sequential(conv, bn)`` (state_dict keys ``.0``/``.1``) with BN folded into the conv in eval
    mode; ``add`` (a residual of the output's shape) is summed onto the output, at inference as
    oneDNN's post-op on channels-last maps."""

    def forward(self, x: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
        conv, bn = self[0], self[1]
        if bn.training:
            out = bn(conv(x))
            return out if add is None else out + add
        fast = _onednn(x)  # oneDNN takes channels-last weights; other paths keep the input's layout
        weight, bias = folded_cached(self, conv.weight, bn,
                                      memory_format=torch.channels_last if fast else torch.contiguous_format)
        if (add is not None and not torch.is_grad_enabled() and fast and conv.groups == 1
                and x.is_contiguous(memory_format=torch.channels_last)):
            return conv_add(x, add, weight, bias, conv.padding, conv.stride, conv.dilation, 1)
        out = F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation)
        return out if add is None else out + add


class ConvBN3d(nn.Sequential):
    def forward(self, x: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
        conv, bn = self[0], self[1]
        if bn.training:
            out = bn(conv(x))
            return out if add is None else out + add
        weight, bias = folded_cached(self, conv.weight, bn, memory_format=torch.channels_last_3d)
        return conv3d(x, weight, bias, conv.stride, conv.padding, add=add)


class DeconvBN3d(nn.Sequential):
    """Stride-2 transposed 3D conv + BN that exactly doubles D, H and W."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        deconv, bn = self[0], self[1]
        if bn.training:
            return bn(deconv(x))
        weight, bias = folded_cached(self, deconv.weight, bn, out_dim=1)  # transposed weights are in×out×k…
        return conv_transpose3d(x, weight, bias, deconv.stride, deconv.padding, deconv.output_padding)


def conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int, pad: int, dilation: int = 1) -> ConvBN2d:
    padding = dilation if dilation > 1 else pad
    return ConvBN2d(nn.Conv2d(in_ch, out_ch, kernel, stride, padding, dilation, bias=False), nn.BatchNorm2d(out_ch))


def conv_bn_3d(in_ch: int, out_ch: int, kernel: int, stride: int, pad: int) -> ConvBN3d:
    return ConvBN3d(Conv3d(in_ch, out_ch, kernel, stride, pad, bias=False), nn.BatchNorm3d(out_ch))


def deconv_bn_3d(in_ch: int, out_ch: int) -> DeconvBN3d:
    return DeconvBN3d(nn.ConvTranspose3d(in_ch, out_ch, 3, padding=1, output_padding=1, stride=2, bias=False),
                      nn.BatchNorm3d(out_ch))


class BasicBlock(nn.Module):
    """Residual block without an activation after the sum (as in GwcNet / CFNet)."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(conv_bn(in_ch, out_ch, 3, stride, 1), Mish())
        self.conv2 = conv_bn(out_ch, out_ch, 3, 1, 1)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = ConvBN2d(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(x), add=self.downsample(x) if self.downsample is not None else x)


class ConvBNMish(nn.Module):
    """1×1 conv + BN + Mish: one pyramid-pooling path (the authors' ``conv2DBatchNormRelu``, whose
    activation is Mish despite the name)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.cbr_unit = nn.Sequential(nn.Conv2d(channels, channels, 1, 1, 0, bias=False), nn.BatchNorm2d(channels),
                                      Mish())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, bn, act = self.cbr_unit
        y = conv(x)
        if bn.training and y.shape[0] * y.shape[2] * y.shape[3] == 1:
            # one pooled value per channel (batch 1, global path) has no batch statistics: use the running ones
            y = F.batch_norm(y, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
        else:
            y = bn(y)
        return act(y)


def pool_kernels(h: int, w: int, levels: int = 4) -> list[tuple[int, int]]:
    """Average-pooling kernels (= strides) of the paths as CFNet derives them: pool sizes
    ``linspace(2, min(h, w), levels)`` cast to int, kernel ``int(h / size) × int(w / size)``, the list
    reversed (smallest kernel first).
    Kernels are clamped at 1 so maps thinner than 2 px (where the original fails) still work."""
    sizes = np.linspace(2, min(h, w), levels, dtype=int)
    return [(max(int(h / s), 1), max(int(w / s), 1)) for s in sizes][::-1]


class PyramidPooling(nn.Module):
    """Four average-pooling paths summed onto the input with weight 1/4 each (ICNet's 'sum' fusion),
    then Mish of the halved sum."""

    def __init__(self, channels: int, levels: int = 4) -> None:
        super().__init__()
        self.path_module_list = nn.ModuleList([ConvBNMish(channels) for _ in range(levels)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[2:]
        total = x
        for kernel, path in zip(pool_kernels(h, w, len(self.path_module_list)), self.path_module_list):
            pooled = path(F.avg_pool2d(x, kernel, stride=kernel))
            total = total + 0.25 * F.interpolate(pooled, size=(h, w), mode="bilinear", align_corners=False)
        return mish(total / 2.0, inplace=True)


def _phase_weights(weight: torch.Tensor, bias: torch.Tensor):
    """A 3×3 kernel applied after a nearest ×2 upsampling, as four 2×2 kernels on the map before it.

    Output pixel (2i + a, 2j + b) of the upsampled map's conv sees input rows i − 1, i, i (a = 0) or
    i, i, i + 1 (a = 1), and the same for columns, so its kernel rows are (w₀, w₁ + w₂) or
    (w₀ + w₁, w₂) over two input rows. The four phase kernels are stacked along the output channels
    in the order (a, b) = (0, 0), (0, 1), (1, 0), (1, 1)."""
    rows = (torch.stack((weight[:, :, 0], weight[:, :, 1] + weight[:, :, 2]), 2),
            torch.stack((weight[:, :, 0] + weight[:, :, 1], weight[:, :, 2]), 2))
    phases = [torch.stack(cols, -1) for r in rows
              for cols in ((r[..., 0], r[..., 1] + r[..., 2]), (r[..., 0] + r[..., 1], r[..., 2]))]
    return torch.cat(phases, 0), bias.repeat(4)


class UpConv(nn.Sequential):
    """``Sequential(Upsample(×2, nearest), conv 3×3 + BN, Mish)`` (the authors' ``upconv``, keys
    ``.1.0``/``.1.1``). At inference on CPU float32 the conv runs on the map *before* the upsampling as
    four 2×2 phase kernels (:func:`_phase_weights`) in one oneDNN conv whose outputs are interleaved
    into the ×2 map: the same sums over 16 instead of 36 taps per output quad (about 2× faster; equal
    to the upsample-then-conv within float noise, the phase weights being sums of the taps)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        up, conv_bn_, act = self
        conv, bn = conv_bn_[0], conv_bn_[1]
        if (bn.training or torch.is_grad_enabled() or not _onednn(x) or conv.groups != 1
                or tuple(conv.kernel_size) != (3, 3) or tuple(conv.padding) != (1, 1)
                or tuple(conv.stride) != (1, 1) or tuple(conv.dilation) != (1, 1)
                or conv.padding_mode != "zeros" or up.scale_factor not in (2, 2.0) or up.mode != "nearest"):
            return act(conv_bn_(up(x)))
        weight, bias = folded_cached(self, conv.weight, bn, memory_format=torch.channels_last,
                                      transform=_phase_weights)
        n, _, h, w = x.shape
        out_ch = conv.out_channels
        # padding 1 around a 2×2 kernel: output (i + a, j + b) of phase (a, b) is its value at (i, j)
        phases = mkldnn_conv(x, weight, bias, [1, 1], [1, 1], [1, 1], 1).permute(0, 2, 3, 1)
        out = x.new_empty(n, h, 2, w, 2, out_ch)
        for a in (0, 1):
            for b in (0, 1):
                p = 2 * a + b
                out[:, :, a, :, b] = phases[:, a:a + h, b:b + w, p * out_ch:(p + 1) * out_ch]
        return act(out.view(n, 2 * h, 2 * w, out_ch).permute(0, 3, 1, 2))


def _upconv(in_ch: int, out_ch: int) -> UpConv:
    return UpConv(nn.Upsample(scale_factor=2, mode="nearest"), conv_bn(in_ch, out_ch, 3, 1, 1), Mish())


def _iconv(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(conv_bn(in_ch, out_ch, 3, 1, 1), Mish())


def _head(in_ch: int, mid_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(conv_bn(in_ch, mid_ch, 3, 1, 1), Mish(), nn.Conv2d(mid_ch, out_ch, 1, bias=False))


class FeatureExtraction(nn.Module):
    """Shared U-shaped feature net; returns gw/concat features at 1/2 … 1/32 (keys ``gw2``…``concat6``)."""

    def __init__(self, in_chans: int, stem: int, blocks: tuple[int, ...], gw: tuple[int, ...],
                 concat: tuple[int, ...], concat_mid: tuple[int, ...]) -> None:
        super().__init__()
        c2, c3, c4, c5, c6 = blocks
        self.firstconv = nn.Sequential(conv_bn(in_chans, stem, 3, 2, 1), Mish(),
                                       conv_bn(stem, stem, 3, 1, 1), Mish(),
                                       conv_bn(stem, stem, 3, 1, 1), Mish())
        self.layer2 = nn.Sequential(BasicBlock(stem, c2, 1))
        self.layer3 = nn.Sequential(BasicBlock(c2, c3, 2))
        self.layer4 = nn.Sequential(BasicBlock(c3, c4, 2))
        self.layer5 = nn.Sequential(BasicBlock(c4, c5, 2))
        self.layer6 = nn.Sequential(BasicBlock(c5, c6, 2))
        self.pyramid_pooling = PyramidPooling(c6)
        self.upconv6, self.iconv5 = _upconv(c6, c5), _iconv(2 * c5, c5)
        self.upconv5, self.iconv4 = _upconv(c5, c4), _iconv(2 * c4, c4)
        self.upconv4, self.iconv3 = _upconv(c4, c3), _iconv(2 * c3, c3)
        self.upconv3, self.iconv2 = _upconv(c3, c2), _iconv(2 * c2, c2)
        for i, ch in enumerate((c2, c3, c4, c5, c6)):
            setattr(self, f"gw{i + 2}", _head(ch, gw[i], gw[i]))
        for i, ch in enumerate((c2, c3, c4, c5, c6)):
            setattr(self, f"concat{i + 2}", _head(ch, concat_mid[i], concat[i]))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        # channels-last: oneDNN's 2D convs run ~2× faster on NHWC; the maps leave in the standard layout
        x2 = self.layer2(self.firstconv(x.contiguous(memory_format=torch.channels_last)))
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        x5 = self.layer5(x4)
        x6 = self.pyramid_pooling(self.layer6(x5))
        d5 = self.iconv5(torch.cat((x5, self.upconv6(x6)), 1))
        d4 = self.iconv4(torch.cat((x4, self.upconv5(d5)), 1))
        d3 = self.iconv3(torch.cat((x3, self.upconv4(d4)), 1))
        d2 = self.iconv2(torch.cat((x2, self.upconv3(d3)), 1))
        maps = {2: d2, 3: d3, 4: d4, 5: d5, 6: x6}
        out = {f"gw{k}": getattr(self, f"gw{k}")(v).contiguous() for k, v in maps.items()}
        out.update({f"concat{k}": getattr(self, f"concat{k}")(v).contiguous() for k, v in maps.items()})
        return out


def residual(block: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``block(x) + x`` for a block ending in a conv+BN, the sum fused into that conv at inference."""
    *body, last = block
    h = x
    for layer in body:
        h = layer(h)
    return last(h, add=x)


def residual_pair(in_ch: int, out_ch: int) -> tuple[nn.Sequential, nn.Sequential]:
    """Two 3D conv pairs: the first ends in Mish, the second is added to its input (``dres0``/``dres1``)."""
    first = nn.Sequential(conv_bn_3d(in_ch, out_ch, 3, 1, 1), Mish(),
                          conv_bn_3d(out_ch, out_ch, 3, 1, 1), Mish())
    second = nn.Sequential(conv_bn_3d(out_ch, out_ch, 3, 1, 1), Mish(),
                           conv_bn_3d(out_ch, out_ch, 3, 1, 1))
    return first, second


class Hourglass(nn.Module):
    """GwcNet 3D hourglass: two stride-2 levels (D, H, W each divisible by 4) with 1×1 skip redirections."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(conv_bn_3d(ch, 2 * ch, 3, 2, 1), Mish())
        self.conv2 = nn.Sequential(conv_bn_3d(2 * ch, 2 * ch, 3, 1, 1), Mish())
        self.conv3 = nn.Sequential(conv_bn_3d(2 * ch, 4 * ch, 3, 2, 1), Mish())
        self.conv4 = nn.Sequential(conv_bn_3d(4 * ch, 4 * ch, 3, 1, 1), Mish())
        self.conv5 = deconv_bn_3d(4 * ch, 2 * ch)
        self.conv6 = deconv_bn_3d(2 * ch, ch)
        self.redir1 = conv_bn_3d(ch, ch, 1, 1, 0)
        self.redir2 = conv_bn_3d(2 * ch, 2 * ch, 1, 1, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv2 = self.conv2(self.conv1(x))
        conv4 = self.conv4(self.conv3(conv2))
        conv5 = mish(self.conv5(conv4), add=self.redir2(conv2))
        return mish(self.conv6(conv5), add=self.redir1(x))


class HourglassUp(nn.Module):
    """CFNet fusion encoder-decoder: the 1/8 volume is downsampled and merged with the 1/16 and 1/32 volumes.

    ``combine3`` and ``redir3`` exist in the authors' model without being used; they are kept so that
    checkpoints load with ``strict=True`` (they receive no gradient).
    """

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1 = Conv3d(ch, 2 * ch, 3, stride=2, padding=1, bias=False)
        self.conv2 = nn.Sequential(conv_bn_3d(2 * ch, 2 * ch, 3, 1, 1), Mish())
        self.conv3 = Conv3d(2 * ch, 4 * ch, 3, stride=2, padding=1, bias=False)
        self.conv4 = nn.Sequential(conv_bn_3d(4 * ch, 4 * ch, 3, 1, 1), Mish())
        self.conv8 = deconv_bn_3d(4 * ch, 2 * ch)
        self.conv9 = deconv_bn_3d(2 * ch, ch)
        self.combine1 = nn.Sequential(conv_bn_3d(4 * ch, 2 * ch, 3, 1, 1), Mish())
        self.combine2 = nn.Sequential(conv_bn_3d(6 * ch, 4 * ch, 3, 1, 1), Mish())
        self.combine3 = nn.Sequential(conv_bn_3d(6 * ch, 4 * ch, 3, 1, 1), Mish())
        self.redir1 = conv_bn_3d(ch, ch, 1, 1, 0)
        self.redir2 = conv_bn_3d(2 * ch, 2 * ch, 1, 1, 0)
        self.redir3 = conv_bn_3d(4 * ch, 4 * ch, 1, 1, 0)

    def forward(self, x: torch.Tensor, volume16: torch.Tensor, volume32: torch.Tensor) -> torch.Tensor:
        # conv1 / conv3 are bare strided convs (no BN, no activation) before the merge, as the authors'
        down16 = self.combine1(torch.cat((self.conv1(x), volume16), 1))
        conv2 = self.conv2(down16)
        down32 = self.combine2(torch.cat((self.conv3(conv2), volume32), 1))
        conv4 = self.conv4(down32)
        conv8 = mish(self.conv8(conv4), add=self.redir2(conv2))
        return mish(self.conv9(conv8), add=self.redir1(x))


def classifier(ch: int) -> nn.Sequential:
    """3D conv head turning a cost feature volume into one matching cost per candidate."""
    return nn.Sequential(conv_bn_3d(ch, ch, 3, 1, 1), Mish(), Conv3d(ch, 1, 3, 1, 1, bias=False))
