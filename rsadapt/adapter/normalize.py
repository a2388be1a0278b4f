"""Input normalisation: raw band values (DN) → network inputs. One module per mode, all B×C×H×W.

- ``dataset``: (x − mean[b]) / std[b] with the training set's statistics (the study's choice: the same
  numbers for training and testing, stored in the card);
- ``image``: per-image, per-band z-score over the pixels that hold data (HMSMNet's habit), so a view's
  gain/offset is removed;
- ``imagenet``: x / (2**bit_depth − 1), then ImageNet mean/std (for generic pretrained backbones);
- ``none``: identity (inputs already normalised).
"""
from __future__ import annotations

import torch
from torch import nn

from ..card import Normalization
from ..errors import RsadaptError
from .stats import Stats

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MODES = ("dataset", "image", "imagenet", "none")


class InputNormalizer(nn.Module):
    """Applies one :class:`rsadapt.card.Normalization`. Buffers are not persistent: the card holds the
    numbers, the weights file holds only the network."""

    def __init__(self, spec: Normalization, in_chans: int) -> None:
        super().__init__()
        if spec.mode not in MODES:
            raise RsadaptError(f"normalization {spec.mode!r} not one of {', '.join(MODES)}")
        self.mode = spec.mode
        self.spec = spec
        mean, std = spec.mean, spec.std
        if spec.mode in ("dataset", "imagenet"):
            if mean is None or std is None or len(mean) != in_chans or len(std) != in_chans:
                raise RsadaptError(f"normalization {spec.mode!r}: need {in_chans} mean/std values, got "
                                   f"mean={mean!r} std={std!r}")
            scale = float(spec.scale) if spec.scale else 1.0
            mean_t = torch.tensor(mean, dtype=torch.float32) * scale
            std_t = torch.tensor(std, dtype=torch.float32) * scale
        else:
            mean_t, std_t = torch.zeros(in_chans), torch.ones(in_chans)
        self.register_buffer("mean", mean_t.view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", std_t.view(1, -1, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[1] != self.mean.shape[1]:
            raise RsadaptError(f"input has {x.shape[1]} bands, the model takes {self.mean.shape[1]}")
        x = x.float()
        if self.mode == "none":
            return x
        if self.mode == "image":
            return image_zscore(x)
        # a pixel with a NaN / Inf band is nodata: the raw fill value 0, as a black-border pixel
        return (finite_or_zero(x) - self.mean) / self.std


def finite_or_zero(x: torch.Tensor) -> torch.Tensor:
    """B×C×H×W ``x`` with every pixel that has a NaN / Inf band set to 0 in all bands (the same values
    where every band is finite)."""
    return x.masked_fill(~torch.isfinite(x).all(dim=1, keepdim=True), 0)


def image_zscore(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per-image, per-band z-score over pixels with data (black borders and pixels with a NaN / Inf band
    ignored, then kept at 0)."""
    x = finite_or_zero(x)
    has_data = (x != 0).any(dim=1, keepdim=True).to(x.dtype)
    count = has_data.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
    mean = (x * has_data).sum(dim=(2, 3), keepdim=True) / count
    var = (((x - mean) * has_data) ** 2).sum(dim=(2, 3), keepdim=True) / count
    return (x - mean) / (var.sqrt() + eps) * has_data


def make_normalization(mode: str, *, stats: Stats | None, in_chans: int, bit_depth: int | None) -> Normalization:
    """The card's description of a normalisation mode, with its numbers."""
    if mode not in MODES:
        raise RsadaptError(f"normalization {mode!r} not one of {', '.join(MODES)}")
    if mode == "dataset":
        if stats is None:
            raise RsadaptError("normalization='dataset' needs stats (run `rsadapt stats SPEC --out stats.json`) "
                               "or choose normalization='image'")
        if stats.bands != in_chans:
            raise RsadaptError(f"stats have {stats.bands} bands but the model takes in_chans={in_chans}")
        return Normalization(mode="dataset", mean=list(stats.mean), std=list(stats.std))
    if mode == "imagenet":
        if bit_depth is None:
            raise RsadaptError("normalization='imagenet' needs the bit depth (from stats or bit_depth=)")
        if in_chans == 3:
            mean, std = list(IMAGENET_MEAN), list(IMAGENET_STD)
        elif in_chans == 1:  # luminance of the ImageNet statistics
            mean, std = [sum(IMAGENET_MEAN) / 3], [sum(IMAGENET_STD) / 3]
        else:
            raise RsadaptError(f"normalization='imagenet' is defined for 1 or 3 bands, not {in_chans}")
        return Normalization(mode="imagenet", mean=mean, std=std, scale=float(2 ** int(bit_depth) - 1))
    return Normalization(mode=mode)
