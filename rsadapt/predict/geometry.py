"""Where tiles go and how much each pixel of a tile counts: windows, blending weights, the overlap a
model needs, and the checks of ``--tile`` / ``--overlap``.

A scene is cut into ``tile``×``tile`` windows that overlap by at least ``overlap`` pixels; tile origins
are multiples of the network's divisor (its coarsest stride) so every tile sees the down-sampling grid of
the whole image. Blending weights are **zero** over the outer 3/8 of every overlap (the pixels that saw the
artificial tile border), ramp up across the middle quarter and are 1 beyond. So 3/8 · overlap must exceed
the distance over which a tile border still moves the output (receptive field plus the searched |d|):
:func:`border_reach` measures it on a model and :func:`overlap_for_reach` turns it into an overlap.
"""
from __future__ import annotations

import math
import sys
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import RsadaptError

DEFAULT_TILE = 1024
DEFAULT_OVERLAP = 128
RAMPS = ("linear", "cosine")


def tile_starts(size: int, tile: int, overlap: int, align: int = 1) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` covering ``[0, size)``: windows of ``tile`` px, consecutive ones sharing at
    least ``overlap`` px, every start a multiple of ``align``. The last window ends at ``size`` and may be
    up to ``align − 1`` px longer than ``tile``; a scene no larger than ``tile`` is one window."""
    if tile <= 0 or overlap < 0 or overlap >= tile:
        raise RsadaptError(f"tiling needs tile > overlap >= 0, got tile={tile} overlap={overlap}")
    if size <= tile:
        return [(0, size)]
    step = max(align, (tile - overlap) // align * align)
    last = (size - tile) // align * align
    starts = list(range(0, last, step)) + [last]
    return [(s, min(s + tile, size) if s != last else size) for s in starts]


def row_bands(height: int, rows: int) -> Iterator[tuple[int, int]]:
    """``(y0, y1)`` bands of ``rows`` rows covering ``[0, height)`` (the last one may be shorter)."""
    for y0 in range(0, height, rows):
        yield y0, min(y0 + rows, height)


def _ramp(length: int, overlap: int, kind: str) -> np.ndarray:
    """Weights along one side of a tile, from its border inwards: 0 over the outer ``(overlap − r)/2``
    px (the pixels that saw the tile border), then a ramp of ``r = overlap/4`` px up to 1 (linear or
    raised cosine) centred on the middle of the overlap, 1 beyond. Two neighbours' ramps are mirror
    images, so their weights sum to 1 across the overlap."""
    ramp_len = max(overlap // 4, 1)
    margin = (overlap - ramp_len) // 2
    w = np.ones(length, dtype=np.float64)
    n = min(length, margin + ramp_len)
    x = np.arange(n, dtype=np.float64)
    t = np.clip((x - margin + 0.5) / ramp_len, 0.0, 1.0)
    if kind == "cosine":
        t = 0.5 - 0.5 * np.cos(np.pi * t)
    w[:n] = t
    return w


def blend_weights(height: int, width: int, overlap: int, *, top: bool, bottom: bool, left: bool, right: bool,
                  ramp: str = "linear") -> np.ndarray:
    """H×W float32 weights of one tile; a flag is True when that side has a neighbouring tile (the scene
    border keeps weight 1 up to the edge)."""
    if ramp not in RAMPS:
        raise RsadaptError(f"blend ramp {ramp!r} not one of {', '.join(RAMPS)}")
    wy = np.ones(height)
    wx = np.ones(width)
    if top:
        wy = wy * _ramp(height, overlap, ramp)
    if bottom:
        wy = wy * _ramp(height, overlap, ramp)[::-1]
    if left:
        wx = wx * _ramp(width, overlap, ramp)
    if right:
        wx = wx * _ramp(width, overlap, ramp)[::-1]
    return np.outer(wy, wx).astype(np.float32)


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and math.isfinite(float(value))


def check_tiling(tile, overlap, align: int = 1) -> None:
    """One-line errors for tile / overlap values the tiler cannot honour (before any rounding)."""
    if not _is_number(tile) or tile <= 0:
        raise RsadaptError(f"--tile must be a positive number of pixels, got {tile}")
    if not _is_number(overlap) or overlap < 0:
        raise RsadaptError(f"--overlap must be a number of pixels >= 0, got {overlap}")
    if tile < align:
        raise RsadaptError(f"--tile {tile} is smaller than the model's divisor {align}: tiles must be at least "
                           f"{align} px (a multiple of {align})")
    if overlap >= tile:
        raise RsadaptError(f"--overlap {overlap} must be smaller than --tile {tile}")


def check_tile_arguments(tile, overlap) -> None:
    """--tile / --overlap as the CLI's help describes them: positive tile, overlap > 0 (3/8 of it must
    exceed the reach of the tile border, which 0 never does) or ``"auto"``, and smaller than the tile."""
    if tile is not None and tile <= 0:
        raise RsadaptError(f"--tile must be a positive number of pixels, got {tile}")
    if overlap is None or overlap == "auto":
        return
    if overlap < 0:
        raise RsadaptError(f"--overlap must be a positive number of pixels or 'auto', got {overlap}")
    if overlap == 0:
        raise RsadaptError("--overlap 0 is not allowed: 3/8 of the overlap must exceed the reach of the tile border "
                           "(use 'auto' to measure it)")
    if tile is not None and overlap >= tile:
        raise RsadaptError(f"--overlap {overlap} must be smaller than --tile {tile}")


def model_divisor(model) -> int:
    """The network's coarsest stride, from its capabilities (1 when unknown)."""
    for obj in (getattr(model, "network", None), model):
        caps = getattr(obj, "capabilities", None)
        if caps is not None and getattr(caps, "divisor", None):
            return int(caps.divisor)
    arch = getattr(getattr(model, "card", None), "arch", "")
    if arch:
        from ..plugins import get_host

        host = get_host()
        if arch in host.models:
            return int(host.models.get(arch).capabilities.divisor)
    return 1


def border_reach(model, *, size: int = 256, in_chans: int | None = None, tol: float = 0.01, seed: int = 0,
                 device=None) -> int:
    """How far (px) the border of a tile still moves the model's output by more than ``tol`` px,
    measured on a random textured pair: the right half of a ``size``-wide pair is cut off and the
    prediction of the remaining half compared with the whole one. Returns ``size // 2`` when the effect
    reaches across the whole half (global operations, or a reach beyond the probe)."""
    in_chans = in_chans or int(getattr(model, "in_chans", 0) or getattr(getattr(model, "card", None), "in_chans", 3))
    align = model_divisor(model)
    size = max(int(math.ceil(size / (2 * align)) * 2 * align), 4 * align)
    gen = torch.Generator().manual_seed(seed)
    base = torch.rand(1, in_chans, size, size + 8, generator=gen)
    base = F.avg_pool2d(base, 3, stride=1, padding=1) * 200 + 20
    left, right = base[..., 4:4 + size], base[..., 2:2 + size]
    device = torch.device(device) if device is not None else next((p.device for p in model.parameters()),
                                                                  torch.device("cpu"))
    left, right = left.to(device), right.to(device)
    half = size // 2
    with torch.inference_mode():
        whole = model(left, right).disparity[0, 0, :, :half]
        cut = model(left[..., :half].contiguous(), right[..., :half].contiguous()).disparity[0, 0]
    moved = ((cut - whole).abs() > tol).any(dim=0).nonzero()
    return int(half - moved.min().item()) if moved.numel() else 0


def overlap_for_reach(reach: int, align: int = 1) -> int:
    """The smallest overlap whose zero-weight margin (3/8 of it) covers ``reach``, rounded up to ``align``."""
    need = int(math.ceil(reach * 8 / 3)) if reach > 0 else 0
    return int(math.ceil(need / align) * align) if align > 1 else need


def auto_overlap(model, tile: int, *, warn: bool = True) -> int:
    """``--overlap auto``: the overlap from the measured border reach of ``model``, capped at half a tile
    (with a warning: the model then cannot be tiled exactly)."""
    probe = min(max(tile, 128), 512)
    reach = border_reach(model, size=probe)
    overlap = overlap_for_reach(reach, model_divisor(model))
    if reach >= probe // 2 or overlap >= tile:
        overlap = tile // 2
        if warn:
            print(f"rsadapt: warning: the tile border moves this model's output over >= {reach} px (a global "
                  f"operation or a very deep aggregation); tiles cannot match a whole-image run exactly; "
                  f"using --overlap {overlap}", file=sys.stderr)
    return overlap
