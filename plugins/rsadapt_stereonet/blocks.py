"""Building blocks of StereoNet (Khamis et al., ECCV 2018) as the authors of the remote-sensing
re-implementation built it in Keras (github Sheng029/StereoMatchingRemoteSensing, ``StereoNet/``):
a Siamese 1/8 feature tower, a signed *difference* cost volume, a 3D-conv filter, soft-argmin, and
colour-guided residual refinement.

Every layer is written in this project's PyTorch style from the facts of their code (kernel sizes,
strides, layer order, activations); the TensorFlow semantics that PyTorch lacks come from
:mod:`rsadapt.nn.tf_ops` ('same' padding, eps-1e-3 BatchNorm, ``tf.image.resize``). Layouts are
PyTorch's B×C×H×W and B×C×D×H×W. Modules are registered, kind by kind, in the order the Keras code
creates its layers, so :func:`rsadapt.nn.keras.keras_state_dict` pairs their weights by name index.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt.nn.fastpath import BufferPool, folded_cached, fused_conv, onednn_inference
from rsadapt.nn.tf_ops import Conv2dSame, Conv3dSame, batch_norm, pad_same, resize_bilinear

# stereonet_config.py: LeakyReLU(alpha=0.2) everywhere a leaky activation is used.
LEAKY_SLOPE = 0.2
# The feature tower's residual blocks are undilated; the refinement's follow the paper's 1, 2, 4, 8, 1, 1.
FEATURE_DILATIONS = (1, 1, 1, 1, 1, 1)
REFINE_DILATIONS = (1, 2, 4, 8, 1, 1)


def conv_same(conv: nn.Module, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``conv`` (a :class:`Conv2dSame` / :class:`Conv3dSame`) applied with another weight and bias."""
    op = F.conv2d if weight.dim() == 4 else F.conv3d
    k, s, d = conv.kernel_size, conv.stride, conv.dilation
    if all(v == 1 for v in s) and all(((kk - 1) * dd) % 2 == 0 for kk, dd in zip(k, d)):
        return op(x, weight, bias, 1, tuple((kk - 1) * dd // 2 for kk, dd in zip(k, d)), d)
    return op(pad_same(x, k, s, d), weight, bias, s, 0, d)


def inference_pool(x: torch.Tensor) -> BufferPool | None:
    """A :class:`BufferPool` for the residual blocks at oneDNN inference, else None."""
    return BufferPool() if not torch.is_grad_enabled() and onednn_inference(x) else None


class ConvBn(nn.Sequential):
    """``Conv(no bias) → BatchNorm → [+ residual] → activation`` (state_dict keys ``.0``, ``.1``);
    ``act`` is ``"relu"``, ``"leaky"`` or ``None``. In eval mode the BatchNorm is folded into the conv
    (the same affine map, one pass less) and the activation runs in place."""

    def __init__(self, conv: nn.Module, channels: int, act: str | None, dims: int = 2) -> None:
        super().__init__(conv, batch_norm(channels, dims))
        self.act = act

    def forward(self, x: torch.Tensor, add: torch.Tensor | None = None, add_inplace: bool = False) -> torch.Tensor:
        """``add_inplace``: at inference, the result may be written into ``add`` (the caller's last use)."""
        conv, bn = self[0], self[1]
        if self.training or not bn.track_running_stats:
            x = bn(conv(x))
            if add is not None:
                x = x + add
            return self._activate(x, inplace=False)
        if onednn_inference(x):  # BN folded once (cached), the residual and the activation fused: one primitive
            fmt = torch.channels_last_3d if conv.weight.dim() == 5 else torch.channels_last
            weight, bias = folded_cached(self, conv.weight, bn, 0, memory_format=fmt)
            return fused_conv(x, conv, weight, bias, self.act, LEAKY_SLOPE, add,
                              add_inplace=add_inplace and not torch.is_grad_enabled())
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        weight = conv.weight * scale.view(-1, *([1] * (conv.weight.dim() - 1)))
        x = conv_same(conv, x, weight, bn.bias - bn.running_mean * scale)
        if add is not None:
            x = x.add_(add) if not torch.is_grad_enabled() else x + add
        return self._activate(x, inplace=not torch.is_grad_enabled())

    def _activate(self, x: torch.Tensor, inplace: bool) -> torch.Tensor:
        if self.act == "relu":
            return F.relu_(x) if inplace else F.relu(x)
        if self.act == "leaky":
            return F.leaky_relu_(x, LEAKY_SLOPE) if inplace else F.leaky_relu(x, LEAKY_SLOPE)
        return x


class ResidualBlock(nn.Module):
    """``conv3×3-BN-leaky → conv3×3-BN → + input → leaky`` at one dilation (their ``ResidualBlock``)."""

    def __init__(self, channels: int, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = ConvBn(Conv2dSame(channels, channels, 3, dilation=dilation, bias=False), channels, "leaky")
        self.conv2 = ConvBn(Conv2dSame(channels, channels, 3, dilation=dilation, bias=False), channels, "leaky")

    def forward(self, x: torch.Tensor, consume: bool = False, pool: BufferPool | None = None) -> torch.Tensor:
        """``consume``: ``x`` is not needed after the block, so at inference its buffer takes the output;
        ``pool``: where the first conv finds a reused buffer for a large map. Both spare fresh full-size
        buffers, whose pages the OS would fault in and clear on every call."""
        mid = pool.zeros(x.shape, x) if pool is not None and not torch.is_grad_enabled() else None
        mid = self.conv1(x, add=mid, add_inplace=True) if mid is not None else self.conv1(x)
        return self.conv2(mid, add=x, add_inplace=consume)  # the residual is added before the 2nd activation


class FeatureExtractor(nn.Module):
    """Three 5×5 stride-2 convs (BN, ReLU) to 1/8, six residual blocks, a plain 3×3 conv (with bias)."""

    def __init__(self, in_chans: int, width: int = 32, dilations: tuple[int, ...] = FEATURE_DILATIONS) -> None:
        super().__init__()
        self.down = nn.ModuleList(
            ConvBn(Conv2dSame(c, width, 5, stride=2, bias=False), width, "relu") for c in (in_chans, width, width))
        self.res = nn.ModuleList(ResidualBlock(width, d) for d in dilations)
        self.head = Conv2dSame(width, width, 3, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.down:
            x = layer(x)
        pool = inference_pool(x)
        for block in self.res:
            x = block(x, consume=True, pool=pool)  # x is this tower's own map
        return self.head(x)


class CostAggregation(nn.Module):
    """Four 3×3×3 convs (BN, leaky) over (D, H, W), then a 3×3×3 conv (with bias) to one channel:
    B×C×D×H×W → the B×D×H×W matching cost."""

    def __init__(self, width: int = 32, layers: int = 4) -> None:
        super().__init__()
        self.convs = nn.ModuleList(ConvBn(Conv3dSame(width, width, 3, bias=False), width, "leaky", dims=3)
                                   for _ in range(layers))
        self.head = Conv3dSame(width, 1, 3, bias=True)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        for layer in self.convs:
            volume = layer(volume)
        return self.head(volume).squeeze(1)


def soft_argmin(cost: torch.Tensor, dmin: int, dmax: int) -> torch.Tensor:
    """Σ_d d · softmax(−cost)_d over the candidates dmin … dmax − 1: B×D×H×W → B×1×H×W (their
    ``DisparityComputation``: ``tf.linspace(dmin, dmax − 1, D)`` weighted by ``softmax(−cost)``)."""
    candidates = torch.arange(dmin, dmax, dtype=cost.dtype, device=cost.device).view(1, -1, 1, 1)
    return (torch.softmax(-cost, dim=1) * candidates).sum(dim=1, keepdim=True)


class Refinement(nn.Module):
    """Colour-guided residual refinement of a coarser disparity (their ``DisparityRefinement``).

    The coarse map is resized bilinearly to the guide image's size and multiplied by the size ratio
    (its values become this scale's pixels); ``[disparity | image]`` goes through a 3×3 conv (BN,
    leaky), six dilated residual blocks and a 3×3 conv (with bias) to the residual, added to the
    upsampled disparity."""

    def __init__(self, in_chans: int, width: int = 32, dilations: tuple[int, ...] = REFINE_DILATIONS) -> None:
        super().__init__()
        self.conv_in = ConvBn(Conv2dSame(1 + in_chans, width, 3, bias=False), width, "leaky")
        self.res = nn.ModuleList(ResidualBlock(width, d) for d in dilations)
        self.head = Conv2dSame(width, 1, 3, bias=True)

    def forward(self, coarse: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        size = image.shape[-2:]
        disparity = resize_bilinear(coarse, size) * (size[0] / coarse.shape[-2])
        x = self.conv_in(torch.cat([disparity, image], dim=1))
        pool = inference_pool(x)
        for block in self.res:
            x = block(x, consume=True, pool=pool)
        return self.head(x) + disparity
