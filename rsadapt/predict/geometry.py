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
DEFAULT_OVERLAP = 128  # the fixed overlap of TiledPredictor and of eval's tiling
# ``rsadapt predict``, predict_scene and rsadapt.predict: measured on the model (see auto_overlap) whenever
# a scene needs more than one tile; a fixed 128 px was too little for networks with a deep aggregation
PREDICT_OVERLAP = "auto"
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


def check_tile_arguments(tile, overlap, *, allow_zero: bool = False) -> None:
    """--tile / --overlap as the CLI's help describes them: positive tile, overlap > 0 (3/8 of it must
    exceed the reach of the tile border, which 0 never does) or ``"auto"``, and smaller than the tile.
    ``allow_zero``: 0 passes here (``predict`` checks it against the scene: :func:`check_zero_overlap`)."""
    if tile is not None and tile <= 0:
        raise RsadaptError(f"--tile must be a positive number of pixels, got {tile}")
    if overlap is None or overlap == "auto":
        return
    if overlap < 0:
        raise RsadaptError(f"--overlap must be a positive number of pixels or 'auto', got {overlap}")
    if overlap == 0:
        if allow_zero:
            return
        raise RsadaptError("--overlap 0 is not allowed: 3/8 of the overlap must exceed the reach of the tile border "
                           "(use 'auto' to measure it)")
    if tile is not None and overlap >= tile:
        raise RsadaptError(f"--overlap {overlap} must be smaller than --tile {tile}")


def aligned_tile(tile: int, align: int = 1) -> int:
    """The tile size the tiler really uses: ``tile`` rounded up to a multiple of the network's divisor."""
    align = max(int(align), 1)
    return int(math.ceil(int(tile) / align) * align)


def one_tile(height: int, width: int, tile: int, align: int = 1) -> bool:
    """True when a ``height``×``width`` scene is a single tile (no seam, the overlap is never used)."""
    t = aligned_tile(tile, align)
    return int(height) <= t and int(width) <= t


def check_zero_overlap(tile: int, sizes, align: int = 1) -> None:
    """``--overlap 0`` is allowed only where one tile covers the scene: elsewhere the tiles' borders (their
    outer 3/8 of the overlap count for nothing) would be blended in. ``sizes``: ``(name, height, width)``."""
    t = aligned_tile(tile, align)
    for name, h, w in sizes:
        if not one_tile(h, w, tile, align):
            raise RsadaptError(f"--overlap 0 needs one tile to cover the scene, but {name} is {h}x{w} and tiles are "
                               f"{t} px (--tile {tile}); give --tile {max(h, w)} or more, or an overlap > 0 / auto")


def check_range_width(disp_range, width: int, what: str = "the image", flag: str = "--disp-range") -> None:
    """Refuse a disparity range reaching beyond the image: with the sign convention of this package (the
    left pixel x is at x − d in the right image) a disparity of magnitude above the width ``W`` sends every
    pixel outside the other view, so each end must satisfy −W ≤ dmin and dmax ≤ W (the span may be up to
    2W: a signed range [−W, W] searches both directions over the whole image). Such a range only adds
    candidates that can never match, at the cost of the whole cost volume."""
    if disp_range is None:
        return
    dmin, dmax = (int(v) for v in disp_range)
    width = int(width)
    if dmin < -width or dmax > width:
        raise RsadaptError(f"{flag} {dmin} {dmax} is wider than {what}, {width} px wide: |dmin| and |dmax| must "
                           f"be at most the width (a disparity beyond ±{width} px maps every pixel outside the "
                           f"other view); narrow the range to [{max(dmin, -width)}, {min(dmax, width)}] or less")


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
    overlap, note = auto_overlap_note(model, tile)
    if note and warn:
        print(f"rsadapt: warning: {note}; using --overlap {overlap}", file=sys.stderr)
    return overlap


# measured overlaps per model, tile, and the identity and version of its weights (an optimiser step or a
# load_state_dict changes the versions, so a changed model is measured again)
_AUTO_CACHE: dict = {}


def _weights_key(model) -> tuple:
    tensors = list(model.state_dict(keep_vars=True).values())
    return tuple((t.data_ptr(), getattr(t, "_version", 0), tuple(t.shape)) for t in tensors if hasattr(t, "data_ptr"))


def auto_overlap_note(model, tile: int) -> tuple[int, str | None]:
    """``(overlap, note)`` of ``--overlap auto`` (see :func:`auto_overlap`); ``note`` says why it is capped at
    half a tile, None when the measured reach fits. Measured once per model, tile and weights in a process."""
    import weakref

    key = (id(model), int(tile), _weights_key(model))
    hit = _AUTO_CACHE.get(key)
    if hit is not None and hit[0]() is model:
        return hit[1]
    probe = min(max(tile, 128), 512)
    reach = border_reach(model, size=probe)
    overlap = overlap_for_reach(reach, model_divisor(model))
    note = None
    if reach >= probe // 2 or overlap >= tile:
        overlap = tile // 2
        note = (f"the tile border moves this model's output over >= {reach} px (a global operation or a very deep "
                f"aggregation); tiles cannot match a whole-image run exactly")
    try:
        ref = weakref.ref(model)
    except TypeError:  # pragma: no cover - every nn.Module takes weak references
        return overlap, note
    if len(_AUTO_CACHE) > 64:
        _AUTO_CACHE.clear()
    _AUTO_CACHE[key] = (ref, (overlap, note))
    return overlap, note


def resolve_overlap(model, tile: int, overlap, sizes, *, warn: bool = True) -> int:
    """The overlap in px a run over scenes of ``sizes`` (``(height, width)`` pairs) uses: an int as given;
    ``"auto"`` / None measured on the model (:func:`auto_overlap`) only when some scene needs more than one
    tile — a scene that is one tile has no seam, and 0 is then used (the same output whatever the overlap)."""
    if overlap is not None and overlap != "auto":
        return int(overlap)
    align = model_divisor(model)
    if all(one_tile(h, w, tile, align) for h, w in sizes):
        return 0
    return auto_overlap(model, tile, warn=warn)
