"""Convolution rewrites that compute the same sums faster on CPU."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def single_output_conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                         padding) -> torch.Tensor:
    """Stride-1 3D conv to one channel (a cost head: B×C×D×H×W → B×1×D'×H×W), as one 2D conv over
    the candidate planes. Each plane goes through a 2D conv whose kD output channels are the
    kernel's depth taps, and output plane d sums tap k of plane d + k − pad: the same sums in another
    order (float noise apart), 2–3× faster than oneDNN's 3D kernel, which vectorises over output
    channels and so runs one output channel at a fraction of its speed. A channels-last input
    (B×D×H×W×C in memory) is read without a copy. ``padding``: three ints (zero padding)."""
    if x.dim() != 5 or weight.dim() != 5 or weight.shape[0] != 1 or weight.shape[1] != x.shape[1]:
        raise ValueError(f"single_output_conv3d: needs a B×C×D×H×W input and a 1×C×kD×kH×kW weight, got "
                         f"{tuple(x.shape)} and {tuple(weight.shape)}")
    if len(padding) != 3:
        raise ValueError(f"single_output_conv3d: padding must be three ints, got {padding!r}")
    b, c, d, h, w = x.shape
    kd, pd = weight.shape[2], padding[0]
    planes = x.permute(0, 2, 1, 3, 4).reshape(b * d, c, h, w)  # a view of a channels-last volume
    taps = F.conv2d(planes, weight[0].transpose(0, 1), None, 1, list(padding[1:]))
    taps = taps.view(b, d, kd, *taps.shape[-2:])
    out_d = d + 2 * pd - kd + 1
    out = taps.new_zeros(b, out_d, *taps.shape[-2:])
    for k in range(kd):  # kD (3) slice additions
        lo, hi = max(0, pd - k), min(out_d, d + pd - k)
        if lo < hi:
            out[:, lo:hi] += taps[:, lo + k - pd:hi + k - pd, k]
    if bias is not None:
        out += bias[0]
    return out.unsqueeze(1)
