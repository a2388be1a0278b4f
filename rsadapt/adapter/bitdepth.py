"""Serving a model to images of another band count or bit depth than its card's.

A model whose card normalises with fixed statistics (``dataset`` or ``imagenet`` mode) learnt them on
images of one bit depth: a 12-bit GaoFen-7 panchromatic band fed to an 8-bit US3D model would sit in a
narrow dark corner of its input range (GF-7 DN ~ 300…1100 of 4095: 8-bit values 20…70). Scaling by the
bit depth alone keeps that contrast wrong, so :class:`BitDepthStretch` maps each view's own 1 %…99 %
percentiles (pixels with data only: finite, not zero in every band) linearly onto 2 %…98 % of the
card's full scale, band by band, before the card's normalisation. ``image``-mode cards need nothing:
their per-image z-score is already independent of the bit depth.

:func:`card_for_target` gives the card a model is rebuilt from for ``in_chans`` bands (the declared
input convs are refitted when the weights load; ``dataset`` statistics are averaged over the card's
bands) and says whether the stretch is needed.
"""
from __future__ import annotations

import copy

import torch
from torch import nn

from ..card import ModelCard
from ..errors import RsadaptError

SOURCE_PERCENTILES = (0.01, 0.99)
TARGET_FRACTIONS = (0.02, 0.98)


class BitDepthStretch(nn.Module):
    """Per view and band: percentiles ``SOURCE_PERCENTILES`` of the data pixels → ``TARGET_FRACTIONS``
    of ``2**bit_depth − 1``; then ``inner`` (the card's normaliser). Pixels without data stay 0."""

    def __init__(self, inner: nn.Module, bit_depth: int) -> None:
        super().__init__()
        self.inner = inner
        self.bit_depth = int(bit_depth)
        self.mode = getattr(inner, "mode", "dataset")
        self.spec = getattr(inner, "spec", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float()
        full = float(2 ** self.bit_depth - 1)
        lo_t, hi_t = (f * full for f in TARGET_FRACTIONS)
        has_data = (torch.isfinite(x) & (x != 0)).any(dim=1, keepdim=True)
        out = torch.zeros_like(x)
        for b in range(x.shape[0]):
            mask = has_data[b, 0]
            for c in range(x.shape[1]):
                band = x[b, c]
                values = band[mask & torch.isfinite(band)]
                if values.numel() < 2:
                    continue
                if values.numel() > 1_000_000:  # quantile's limit; a strided sample is as good for 1 %
                    values = values[:: values.numel() // 1_000_000 + 1]
                lo, hi = torch.quantile(values, torch.tensor(SOURCE_PERCENTILES, dtype=values.dtype)).tolist()
                gain = (hi_t - lo_t) / max(hi - lo, 1e-6)
                out[b, c] = torch.where(mask, (band - lo) * gain + lo_t, torch.zeros_like(band))
        return self.inner(out)


def card_for_target(card: ModelCard, *, in_chans: int | None = None, bit_depth: int | None = None,
                    where: str = "") -> tuple[ModelCard, bool]:
    """The card to rebuild the model from for images of ``in_chans`` bands and ``bit_depth`` bits, and
    whether :class:`BitDepthStretch` must precede its normaliser."""
    where = where or card.name
    out = card
    if in_chans is not None and int(in_chans) != card.in_chans:
        k = int(in_chans)
        if k < 1:
            raise RsadaptError(f"{where}: in_chans must be ≥ 1, got {in_chans}")
        out = copy.deepcopy(card)
        out.in_chans = k
        norm = out.normalization
        if norm.mode in ("dataset", "imagenet") and norm.mean and norm.std:
            mean = sum(norm.mean) / len(norm.mean)
            std = sum(norm.std) / len(norm.std)
            norm.mean, norm.std = [mean] * k, [std] * k
        out.provenance = {**(out.provenance or {}), "band_refit": {"from": card.in_chans, "to": k}}
    stretch = (bit_depth is not None and card.bit_depth is not None and int(bit_depth) != int(card.bit_depth)
               and card.normalization.mode in ("dataset", "imagenet"))
    return out, stretch
