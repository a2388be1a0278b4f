"""Inputs of any H×W: pad both views to the network's divisor, crop every output back."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def pad_to_divisor(left: torch.Tensor, right: torch.Tensor, divisor: int, mode: str = "replicate"
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Both views padded on the bottom/right to multiples of ``divisor`` (``replicate`` by default:
    a zero border would be matched as a flat, dark band)."""
    h, w = left.shape[-2:]
    pad = (0, (-w) % divisor, 0, (-h) % divisor)
    if not any(pad):
        return left, right
    return F.pad(left, pad, mode=mode), F.pad(right, pad, mode=mode)


def crop_to(x: torch.Tensor, height: int, width: int, scale: int = 1) -> torch.Tensor:
    """A 1/scale map of the padded input cropped to ceil(H/scale)×ceil(W/scale)."""
    return x[..., : -(-height // scale), : -(-width // scale)]
