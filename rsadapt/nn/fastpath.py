"""The CPU inference fast path every plugin shares: one policy, the conv + BN folding, oneDNN calls.

**Policy** (:func:`onednn_enabled`, :func:`onednn_inference`): the fused oneDNN primitives run on CPU
float32 tensors of a build with oneDNN, only while PyTorch's own switch is on
(``torch.backends.mkldnn.flags(enabled=False)`` turns them off, as it does PyTorch's), never while
``torch.use_deterministic_algorithms(True)`` is in force, and never while a graph is being traced,
scripted, exported or compiled (those see the portable ``F.conv*`` path, which every exporter knows).
Inference-only primitives also need autograd off.

**Folding** (:func:`fold_bn`, :func:`folded_cached`): an eval-mode BatchNorm folded into the conv
before it, cached on the module between calls and recomputed when any tensor involved is replaced or
changed in place (:func:`tensor_key`). With autograd on (frozen BN while fine-tuning) it is folded
afresh each call so gradients reach the weights.

**oneDNN calls** (:func:`conv_pointwise`, :func:`conv_add`, :func:`conv_transpose_pointwise`,
:func:`mkldnn_conv`): the private ``torch.ops.mkldnn`` / ``aten.mkldnn_convolution`` entry points are
called here only, so a PyTorch change to them is one file's fix.

:class:`ConvBnAct` is ``Sequential(conv, bn[, act])`` (state_dict keys ``.0`` / ``.1`` as before) that
runs, at inference, as one fused primitive on channels-last maps.
"""
from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn

from .tf_ops import Conv2dSame, Conv3dSame, ConvTranspose3dSame, _transpose_same, pad_same

ACTS = {"relu": "relu", "leaky": "leaky_relu", None: "none"}


def _tracing() -> bool:
    if torch.jit.is_tracing() or torch.jit.is_scripting():
        return True
    if torch.onnx.is_in_onnx_export():
        return True
    compiler = getattr(torch, "compiler", None)
    return bool(compiler is not None and compiler.is_compiling())


def onednn_enabled(x: torch.Tensor) -> bool:
    """Whether ``x`` may take the oneDNN primitives (see the module's policy)."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and torch.backends.mkldnn.is_available()
            and torch.backends.mkldnn.enabled and not torch.are_deterministic_algorithms_enabled()
            and not _tracing())


def onednn_inference(x: torch.Tensor) -> bool:
    """:func:`onednn_enabled` without autograd: the inference-only fused primitives apply."""
    return not torch.is_grad_enabled() and onednn_enabled(x)


def tensor_key(t: torch.Tensor) -> tuple:
    """What tells that a cached derivative of ``t`` is stale: its storage address, version counter, dtype
    and device. An inference tensor (a model loaded under ``torch.inference_mode``) has no version
    counter, and cannot be changed in place outside inference mode either, so its address suffices."""
    version = -1 if t.is_inference() else t._version
    return (t.data_ptr(), version, t.dtype, t.device)


def fold_bn(conv_weight: torch.Tensor, bn: nn.modules.batchnorm._BatchNorm, out_dim: int = 0):
    """Conv weight and bias with an eval-mode BatchNorm folded in (``out_dim``: the weight's output axis,
    1 for transposed convs)."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    shape = [1] * conv_weight.dim()
    shape[out_dim] = -1
    return conv_weight * scale.view(shape), bn.bias - bn.running_mean * scale


def folded_cached(owner: nn.Module, conv_weight: torch.Tensor, bn: nn.modules.batchnorm._BatchNorm,
                  out_dim: int = 0, memory_format=torch.contiguous_format, transform=None):
    """:func:`fold_bn`, cached on ``owner`` without autograd (``transform(weight, bias)`` applied once)."""
    if torch.is_grad_enabled():
        return fold_bn(conv_weight, bn, out_dim)
    parts = (conv_weight, bn.weight, bn.bias, bn.running_mean, bn.running_var)
    key = tuple(tensor_key(t) for t in parts) + (bn.eps, out_dim, memory_format, transform)
    cached = owner.__dict__.get("_folded_cache")
    if cached is None or cached[0] != key:
        with torch.inference_mode(False), torch.no_grad():  # ordinary tensors: the module stays copyable
            weight, bias = fold_bn(conv_weight, bn, out_dim)
            if transform is not None:
                weight, bias = transform(weight, bias)
            cached = (key, weight.contiguous(memory_format=memory_format), bias)
        owner.__dict__["_folded_cache"] = cached
    return cached[1], cached[2]


def channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last_3d if x.dim() == 5 else torch.channels_last)


def conv_pointwise(x, weight, bias, padding, stride, dilation, groups, act: str | None = None,
                   slope: float = 0.0) -> torch.Tensor:
    """oneDNN conv (2D / 3D) + activation (``relu``, ``leaky``, None) on channels-last maps, inference."""
    scalars = [slope] if act == "leaky" else []
    return torch.ops.mkldnn._convolution_pointwise(channels_last(x), channels_last(weight), bias, list(padding),
                                                   list(stride), list(dilation), groups, ACTS[act], scalars, "")


def conv_add(x, add, weight, bias, padding, stride, dilation, groups, act: str | None = None,
             slope: float = 0.0) -> torch.Tensor:
    """oneDNN conv + ``add`` (a residual of the output's shape) + activation, inference."""
    scalars = [slope] if act == "leaky" else []
    return torch.ops.mkldnn._convolution_pointwise.binary(
        channels_last(x), channels_last(add), channels_last(weight), bias, list(padding), list(stride),
        list(dilation), groups, "add", None, None if act is None else ACTS[act], scalars, None if act is None else "")


def conv_add_(x, add, weight, bias, padding, stride, dilation, groups, act: str | None = None,
              slope: float = 0.0) -> torch.Tensor:
    """:func:`conv_add` written into ``add`` itself (oneDNN's sum post-op accumulates into its
    destination): no new output buffer, so no fresh pages to fault in. ``add`` must be channels-last,
    contiguous in that format, and needed by nobody afterwards."""
    if not add.is_contiguous(memory_format=torch.channels_last if add.dim() == 4 else torch.channels_last_3d):
        raise ValueError("conv_add_: the residual must be channels-last")
    scalars = [slope] if act == "leaky" else []
    return torch.ops.mkldnn._convolution_pointwise_.binary(
        add, channels_last(x), channels_last(weight), bias, list(padding), list(stride), list(dilation), groups,
        "add", None, None if act is None else ACTS[act], scalars, None if act is None else "")


def conv_transpose_pointwise(x, weight, bias, padding, output_padding, stride, dilation, groups,
                             act: str | None = None, slope: float = 0.0) -> torch.Tensor:
    """oneDNN transposed conv + activation on channels-last maps, inference (PyTorch's own CPU kernel for
    transposed 3D convs is its slow reference one)."""
    scalars = [slope] if act == "leaky" else []
    return torch.ops.mkldnn._convolution_transpose_pointwise(
        channels_last(x), weight, bias, list(padding), list(output_padding), list(stride), list(dilation), groups,
        ACTS[act], scalars, "")


def subpixel_applies(kernel, stride, dilation, groups) -> bool:
    """Whether :func:`transpose_same_subpixel` computes this Keras-'same' transposed conv: no dilation or
    groups, and per axis ``s ≤ k ≤ s + 1`` (so Keras' crop starts at 0 and leaves no gap), e.g. 3 / 2."""
    return (groups == 1 and all(d == 1 for d in dilation)
            and all(s <= k <= s + 1 for k, s in zip(kernel, stride)))


def transpose_same_subpixel(x, weight, bias, kernel, stride, act: str | None = None, slope: float = 0.0):
    """A Keras-'same' transposed 3D conv (``weight`` I×O×kD×kH×kW, bias, activation) as one ordinary oneDNN
    conv per output phase, inference.

    Output ``s·m + p`` along an axis sums ``x[m − j]·w[p + s·j]`` over the taps ``j`` with ``p + s·j < k``:
    for each of the ``∏s`` phases that is a correlation of ``x`` with the taps in reverse order, padded
    ``taps − 1`` in front, whose first ``n`` outputs are the phase's samples. The same products as the
    transposed conv, without the zero-inserted input PyTorch's oneDNN deconvolution runs on 3D volumes
    (5-10× slower on a 2-core CPU); the phases are written into one channels-last output."""
    nd = len(kernel)
    sizes = x.shape[2:]
    out = torch.empty((x.shape[0], weight.shape[1], *[n * s for n, s in zip(sizes, stride)]), dtype=x.dtype,
                      device=x.device, memory_format=torch.channels_last_3d if nd == 3 else torch.channels_last)
    x = channels_last(x)
    phases = [[(p, list(range(p, k, s))[::-1]) for p in range(s)] for k, s in zip(kernel, stride)]
    for combo in itertools.product(*phases):
        w = weight
        for axis, (_, taps) in enumerate(combo):
            w = w.index_select(2 + axis, torch.tensor(taps, device=weight.device))
        padding = [len(taps) - 1 for _, taps in combo]
        part = conv_pointwise(x, w.transpose(0, 1), bias, padding, [1] * nd, [1] * nd, 1, act, slope)
        crop = (slice(None), slice(None)) + tuple(slice(0, n) for n in sizes)
        where = (slice(None), slice(None)) + tuple(slice(p, None, s) for (p, _), s in zip(combo, stride))
        out[where] = part[crop]
    return out


def mkldnn_conv(x, weight, bias, padding, stride, dilation, groups) -> torch.Tensor:
    """oneDNN conv that autograd can differentiate (channels-last in, channels-last out)."""
    return torch.ops.aten.mkldnn_convolution(channels_last(x), channels_last(weight), bias, list(padding),
                                             list(stride), list(dilation), groups)


def fused_conv(x: torch.Tensor, conv: nn.Module, weight: torch.Tensor, bias, act: str | None, slope: float,
               add: torch.Tensor | None = None, add_inplace: bool = False) -> torch.Tensor:
    """``conv`` (plain, Keras-'same' or transposed, 2D / 3D) with ``weight`` / ``bias`` (BN folded in),
    + optional residual ``add`` + activation, as one oneDNN primitive; the output stays channels-last.
    ``add_inplace``: write the result into ``add`` (a channels-last residual nobody needs afterwards)."""
    if isinstance(conv, nn.ConvTranspose3d):
        if add is not None:
            raise ValueError("fused_conv: no residual for a transposed conv")
        if isinstance(conv, ConvTranspose3dSame):
            if subpixel_applies(conv.kernel_size, conv.stride, conv.dilation, conv.groups):
                return transpose_same_subpixel(x, weight, bias, conv.kernel_size, conv.stride, act, slope)
            # the full output, then Keras' crop (the act commutes)
            full = conv_transpose_pointwise(x, weight, bias, [0, 0, 0], [0, 0, 0], conv.stride, conv.dilation,
                                            conv.groups, act, slope)
            return _transpose_same(full, x, conv.kernel_size, conv.stride)
        return conv_transpose_pointwise(x, weight, bias, conv.padding, conv.output_padding, conv.stride,
                                        conv.dilation, conv.groups, act, slope)
    if isinstance(conv, (Conv2dSame, Conv3dSame)):
        reach = [(k - 1) * d for k, d in zip(conv.kernel_size, conv.dilation)]
        if all(s == 1 for s in conv.stride) and all(r % 2 == 0 for r in reach):
            padding = [r // 2 for r in reach]  # TF's 'same' is symmetric here: no padded copy
        else:
            x, padding = pad_same(x, conv.kernel_size, conv.stride, conv.dilation), [0] * len(conv.kernel_size)
    else:
        padding = list(conv.padding)
    planar = (weight.dim() == 5 and conv.kernel_size[0] == 1 and conv.stride[0] == 1 and padding[0] == 0
              and conv.groups == 1)
    if add is not None:
        fmt = torch.channels_last if add.dim() == 4 else torch.channels_last_3d
        inplace = add_inplace and add.is_contiguous(memory_format=fmt)
        if inplace and planar:
            return _planes_conv(x, weight, bias, padding, conv.stride, conv.dilation, act, slope, into=add)
        op = conv_add_ if inplace else conv_add
        if act not in (None, "relu"):  # oneDNN fuses only a ReLU after the sum: the other activation in place
            out = op(x, add, weight, bias, padding, conv.stride, conv.dilation, conv.groups)
            return F.leaky_relu_(out, slope) if act == "leaky" else out
        return op(x, add, weight, bias, padding, conv.stride, conv.dilation, conv.groups, act, slope)
    if planar:
        return _planes_conv(x, weight, bias, padding, conv.stride, conv.dilation, act, slope)
    return conv_pointwise(x, weight, bias, padding, conv.stride, conv.dilation, conv.groups, act, slope)


def _as_planes(v: torch.Tensor) -> torch.Tensor:
    """A channels-last B×C×D×H×W volume seen as its B·D planes, B·D×C×H×W channels-last (no copy)."""
    b, c, d, h, w = v.shape
    return v.permute(0, 2, 3, 4, 1).reshape(b * d, h, w, c).permute(0, 3, 1, 2)


def _planes_conv(x, weight, bias, padding, stride, dilation, act, slope, into=None) -> torch.Tensor:
    """A ``(1, kH, kW)`` 3D conv as a 2D one over the B·D planes of a channels-last volume (the same
    memory seen as B·D×C×H×W channels-last: no copy), which oneDNN runs 10-30 % faster on a 2-core CPU.
    ``into``: a channels-last volume of the output's shape the result is summed into, in place."""
    x = channels_last(x)
    b, c, d, h, w = x.shape
    planes = _as_planes(x)
    if into is not None:
        conv_add_(planes, _as_planes(into), weight.squeeze(2), bias, padding[1:], stride[1:], dilation[1:], 1,
                  act if act in (None, "relu") else None, slope)
        return F.leaky_relu_(into, slope) if act == "leaky" else into
    out = conv_pointwise(planes, weight.squeeze(2), bias, padding[1:], stride[1:], dilation[1:], 1, act, slope)
    o, ho, wo = out.shape[1:]
    return channels_last(out).permute(0, 2, 3, 1).reshape(b, d, ho, wo, o).permute(0, 4, 1, 2, 3)


class BufferPool:
    """Buffers reused across the layers of one inference call, for maps large enough that a fresh
    allocation is a fresh ``mmap`` (glibc maps blocks above 32 MB anew each time): the OS faults in and
    clears every page of every such map, on a 2-core CPU a quarter of a 1024² forward. A layer takes a
    zeroed buffer of the shape it needs and sums its output into it (:func:`conv_add_`, oneDNN's in-place
    sum), which costs one clearing pass instead of the page faults. Smaller maps are left to the
    allocator (``zeros`` returns None)."""

    MIN_BYTES = 32 * 2**20

    def __init__(self) -> None:
        self._free: dict[tuple, torch.Tensor] = {}

    def worth(self, like: torch.Tensor) -> bool:
        return like.numel() * like.element_size() >= self.MIN_BYTES

    def zeros(self, shape, like: torch.Tensor) -> torch.Tensor | None:
        """A zeroed channels-last buffer of ``shape`` with ``like``'s dtype and device (the same one on
        every call for a shape), or None when such a map is small enough for the allocator."""
        shape = tuple(shape)
        if math.prod(shape) * like.element_size() < self.MIN_BYTES:
            return None
        buf = self._free.get(shape)
        if buf is None:
            fmt = torch.channels_last_3d if len(shape) == 5 else torch.channels_last
            buf = self._free[shape] = torch.empty(shape, dtype=like.dtype, device=like.device,
                                                  memory_format=fmt)
        return buf.zero_()


class ConvBnAct(nn.Sequential):
    """``Sequential(conv, bn[, act])`` (an ``nn.ReLU`` or ``nn.LeakyReLU``) whose eval-mode inference is one
    oneDNN primitive: BN folded into the conv, a residual ``add`` (summed before the activation) and the
    activation fused; elsewhere (training, autograd, other devices, the policy off) the layers in turn."""

    def forward(self, x: torch.Tensor, add: torch.Tensor | None = None, add_inplace: bool = False) -> torch.Tensor:
        """``add_inplace``: at inference the result may be written into ``add`` (the caller's last use)."""
        conv, bn = self[0], self[1]
        if bn.training or not onednn_inference(x) or conv.padding_mode != "zeros":
            out = bn(conv(x))
            if add is not None:
                out = out + add
            return self[2](out) if len(self) > 2 else out
        act, slope = None, 0.0
        if len(self) > 2:
            layer = self[2]
            if isinstance(layer, nn.ReLU):
                act = "relu"
            elif isinstance(layer, nn.LeakyReLU):
                act, slope = "leaky", float(layer.negative_slope)
            else:
                raise TypeError(f"ConvBnAct: unsupported activation {type(layer).__name__}")
        out_dim = 1 if isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d)) else 0
        fmt = torch.contiguous_format  # transposed weights go to oneDNN as they are
        if out_dim == 0:
            fmt = torch.channels_last_3d if conv.weight.dim() == 5 else torch.channels_last
        weight, bias = folded_cached(self, conv.weight, bn, out_dim, memory_format=fmt)
        return fused_conv(x, conv, weight, bias, act, slope, add, add_inplace=add_inplace)
