"""Cost volumes shared by the ports of Keras networks (DSMNet, StereoNet)."""
from __future__ import annotations

import torch


def difference_volume(left: torch.Tensor, right: torch.Tensor, dmin: int, dmax: int) -> torch.Tensor:
    """B×C×D×H×W volume whose plane k is ``left(x) − right(x − d)``, d = dmin + k, for the signed
    candidates d in [dmin, dmax) at the features' scale; the whole feature vector is 0 where ``x − d``
    falls outside the image (the zero-padded shifts of the authors' Keras volumes). Channels-last
    features (the oneDNN fast path's) give a channels-last volume, which its 3D convs read as it is."""
    b, c, h, w = left.shape
    fmt = torch.contiguous_format
    if c > 1 and left.is_contiguous(memory_format=torch.channels_last):
        fmt = torch.channels_last_3d
    volume = torch.empty((b, c, dmax - dmin, h, w), dtype=left.dtype, device=left.device, memory_format=fmt)
    volume.zero_()
    for k, d in enumerate(range(dmin, dmax)):
        if d >= w or -d >= w:
            continue
        if d > 0:
            volume[:, :, k, :, d:] = left[..., d:] - right[..., :-d]
        elif d < 0:
            volume[:, :, k, :, :d] = left[..., :d] - right[..., -d:]
        else:
            volume[:, :, k] = left - right
    return volume
