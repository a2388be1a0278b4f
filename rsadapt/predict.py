"""Tiled whole-scene inference with feathered blending and bounded memory.

A scene is cut into ``tile``×``tile`` windows that overlap by at least ``overlap`` pixels. Each window is
run through the model on its own; the predictions are blended with weights that are **zero** over
the outer 3/8 of every overlap (where the network saw the artificial tile border), ramp up (linear or
cosine) across the middle quarter and are 1 beyond, then divided by the summed weights. Two rules make
the result match a whole-image run of the same model:

- **3/8 · overlap ≥ the distance over which the tile border still changes the output** (receptive
  field radius plus the |d| the right view is searched over). The default 128 px keeps 48 px: enough
  for compact networks (the 2048² test model matches the whole image within 0.05 px). Networks with
  a deep 1/16-scale cost aggregation reach further (hmsmnet_tiny: a 10-σ impulse still moves the output
  by 0.01 px 90 px away), so raise ``--overlap`` to 256–512 for them. A network with a *global*
  operation (HMSMNet's squeeze-excitation fusion averages over the whole image) can never be tiled
  exactly: with 512 px tiles and 256 px overlap its tiled output differs by up to ~0.15 px.
- **tile origins are multiples of the network's divisor** (its coarsest stride): every tile then sees
  the same down-sampling grid as the whole image.

Per-image normalisation (``"image"`` cards) is computed over the **scene**, not per tile — otherwise each
tile would get its own gain/offset and the seams would show; the tiles are z-scored with the scene's
per-band statistics and the model's own normaliser is bypassed for the run.

Memory is bounded by one row of tiles, independent of the scene height: windows are read through
:func:`rsadapt.io.open_raster`, predictions are accumulated into float32 ``numpy.memmap`` files next
to the output (mapped one tile row at a time) and the output TIFF is written tile by tile from them.
Pixels where the left image holds no data (all bands 0 or the file's nodata value) are written as
nodata (−999).

The module is callable: ``rsadapt.predict(model, left, right, *, tta=None)`` is the numpy API
(:func:`rsadapt.numpy_api.predict`), an H×W float32 disparity of two H×W(×C) arrays.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import torch
import torch.nn.functional as F

from .errors import RsadaptError

DEFAULT_TILE = 1024
DEFAULT_OVERLAP = 128
OUTPUT_NODATA = -999.0
RAMPS = ("linear", "cosine")


# -- geometry -----------------------------------------------------------------------------------------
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


def model_divisor(model) -> int:
    """The network's coarsest stride, from its capabilities (1 when unknown)."""
    for obj in (getattr(model, "network", None), model):
        caps = getattr(obj, "capabilities", None)
        if caps is not None and getattr(caps, "divisor", None):
            return int(caps.divisor)
    arch = getattr(getattr(model, "card", None), "arch", "")
    if arch:
        from .plugins import get_host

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


# -- sources --------------------------------------------------------------------------------------------
class ArrayRaster:
    """An in-memory H×W×C array with the :class:`rsadapt.io.Raster` window interface (evaluation)."""

    mode = "array"

    def __init__(self, array: np.ndarray, nodata: float | None = None) -> None:
        array = np.asarray(array)
        self.array = array[..., None] if array.ndim == 2 else array
        self.shape = self.array.shape
        self.dtype = self.array.dtype
        self.nodata = nodata

    def read_window(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        return self.array[y0:y1, x0:x1]


def data_mask(window: np.ndarray, nodata: float | None = None) -> np.ndarray:
    """H×W bool: True where a pixel holds data — not all bands 0, not all bands ``nodata``, all finite."""
    w = np.asarray(window)
    if w.ndim == 2:
        w = w[..., None]
    mask = np.any(w != 0, axis=-1)
    if np.issubdtype(w.dtype, np.floating):
        mask &= np.all(np.isfinite(w), axis=-1)
    if nodata is not None and math.isfinite(float(nodata)) and float(nodata) != 0.0:
        mask &= ~np.all(w == nodata, axis=-1)
    return mask


def finite_or_zero(window: np.ndarray) -> np.ndarray:
    """``window`` (H×W×C float) with every pixel that has a NaN / Inf band set to 0 in all bands: such a
    pixel is nodata (the network never sees the non-finite value, which would spread over the whole
    prediction through convolutions and normalisation)."""
    if not np.issubdtype(window.dtype, np.floating):
        return window
    bad = ~np.all(np.isfinite(window), axis=-1)
    if bad.any():
        window = window.copy() if not window.flags.writeable else window
        window[bad] = 0
    return window


def count_nonfinite(raster, rows: int = 512) -> int:
    """Pixels of a raster with a NaN / Inf band (0 for integer rasters), streamed in row bands."""
    if not np.issubdtype(np.dtype(raster.dtype), np.floating):
        return 0
    h, w = raster.shape[:2]
    bad = 0
    for y0, y1 in _row_bands(h, rows):
        win = np.asarray(raster.read_window(y0, y1, 0, w)).reshape(y1 - y0, w, -1)
        bad += int(np.count_nonzero(~np.all(np.isfinite(win), axis=-1)))
    return bad


def check_tiling(tile, overlap, align: int = 1) -> None:
    """One-line errors for tile / overlap values the tiler cannot honour (before any rounding)."""
    def number(value) -> bool:
        return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
            and math.isfinite(float(value))

    if not number(tile) or tile <= 0:
        raise RsadaptError(f"--tile must be a positive number of pixels, got {tile}")
    if not number(overlap) or overlap < 0:
        raise RsadaptError(f"--overlap must be a number of pixels >= 0, got {overlap}")
    if tile < align:
        raise RsadaptError(f"--tile {tile} is smaller than the model's divisor {align}: tiles must be at least "
                           f"{align} px (a multiple of {align})")
    if overlap >= tile:
        raise RsadaptError(f"--overlap {overlap} must be smaller than --tile {tile}")


# A lower bound of what one disparity candidate costs per pixel of the 1/4-resolution grid the
# networks here build their finest cost volume on: 16 float32 channels (real volumes hold 2x-4x more,
# plus the aggregation's intermediates).
COST_BYTES_PER_CANDIDATE = 16 * 4
from .utils import MEMORY_LIMIT_ENV, memory_limit  # noqa: E402  (re-exported)


def cost_volume_bytes(disp_range, height: int, width: int) -> int:
    """Lower-bound estimate of the cost volume of one ``height``×``width`` input over ``disp_range``."""
    dmin, dmax = (int(v) for v in disp_range)
    candidates = max(-(-(dmax - dmin) // 4), 1)
    return candidates * (-(-int(height) // 4)) * (-(-int(width) // 4)) * COST_BYTES_PER_CANDIDATE


def check_cost_volume(model, height: int, width: int, device=None, what: str = "input") -> None:
    """Refuse, before any allocation, a disparity range whose cost volume cannot fit in memory."""
    disp_range = getattr(model, "disp_range", None)
    if disp_range is None:
        return
    need = cost_volume_bytes(disp_range, height, width)
    limit, source = memory_limit(device)
    if need > limit:
        gib = 2 ** 30
        raise RsadaptError(f"--disp-range {int(disp_range[0])} {int(disp_range[1])} needs a cost volume of at least "
                           f"{need / gib:.1f} GiB for a {height}x{width} {what}, more than the {limit / gib:.1f} GiB "
                           f"limit ({source}); narrow the range or use smaller tiles (--tile)")


def _row_bands(height: int, rows: int) -> Iterator[tuple[int, int]]:
    for y0 in range(0, height, rows):
        yield y0, min(y0 + rows, height)


def scene_band_stats(raster, rows: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and std over the pixels with any non-zero band — exactly what ``image``
    normalisation (:func:`rsadapt.adapter.image_zscore`) computes on a whole image — streamed in row bands."""
    h, w, c = raster.shape
    count = 0.0
    total = np.zeros(c)
    total_sq = np.zeros(c)
    for y0, y1 in _row_bands(h, rows):
        win = np.asarray(raster.read_window(y0, y1, 0, w)).reshape(y1 - y0, w, c)
        m = np.any(win != 0, axis=-1)
        if np.issubdtype(win.dtype, np.floating):
            m &= np.all(np.isfinite(win), axis=-1)  # NaN / Inf pixels are nodata
        vals = win[m].astype(np.float64)
        count += vals.shape[0]
        total += vals.sum(axis=0)
        total_sq += np.square(vals).sum(axis=0)
    if count == 0:
        return np.zeros(c), np.ones(c)
    mean = total / count
    var = np.maximum(total_sq / count - mean ** 2, 0.0)
    return mean, np.sqrt(var)


# -- the tiler ------------------------------------------------------------------------------------------
@dataclass
class _SceneNorm:
    """Scene-wide z-score replacing a per-image normaliser (left and right views have their own)."""

    left: tuple[np.ndarray, np.ndarray]
    right: tuple[np.ndarray, np.ndarray]


def _uses_image_normalization(model) -> bool:
    normalizer = getattr(model, "normalizer", None)
    return getattr(normalizer, "mode", None) == "image"


@contextlib.contextmanager
def _bypassed_normalizer(model):
    """Swap the model's normaliser for the identity while tiles arrive already normalised."""
    from .adapter.normalize import InputNormalizer
    from .card import Normalization

    original = model.normalizer
    model.normalizer = InputNormalizer(Normalization(mode="none"), int(original.mean.shape[1])).to(original.mean.device)
    try:
        yield
    finally:
        model.normalizer = original


def _zscore(tile: np.ndarray, stats: tuple[np.ndarray, np.ndarray], eps: float = 1e-6) -> np.ndarray:
    mean, std = stats
    has_data = np.any(tile != 0, axis=-1, keepdims=True)
    return ((tile - mean) / (std + eps) * has_data).astype(np.float32)


class TiledPredictor:
    """Run a stereo model over scenes of any size, tile by tile (see the module docstring).

    ``model`` is a :class:`rsadapt.adapter.SatelliteModel` (or any module with the same
    ``forward(left_raw, right_raw) -> StereoOutput`` and, for the right view, ``predict_right``).
    ``align`` defaults to the network's divisor.
    """

    def __init__(self, model, *, tile: int = DEFAULT_TILE, overlap: int = DEFAULT_OVERLAP, ramp: str = "linear",
                 device: str | torch.device | None = None, align: int | None = None, progress: bool | None = None):
        if ramp not in RAMPS:
            raise RsadaptError(f"blend ramp {ramp!r} not one of {', '.join(RAMPS)}")
        self.model = model
        self.align = int(align) if align else model_divisor(model)
        check_tiling(tile, overlap, self.align)
        self.tile = int(math.ceil(int(tile) / self.align) * self.align)
        self.overlap = int(math.ceil(int(overlap) / self.align) * self.align)
        if not 0 <= self.overlap < self.tile:
            raise RsadaptError(f"--overlap {overlap} must be smaller than --tile {tile}")
        self.ramp = ramp
        self.device = torch.device(device) if device is not None else next(
            (p.device for p in model.parameters()), torch.device("cpu"))
        self.progress = progress

    def windows(self, height: int, width: int) -> list[tuple[int, int, int, int]]:
        rows = tile_starts(height, self.tile, self.overlap, self.align)
        cols = tile_starts(width, self.tile, self.overlap, self.align)
        return [(y0, y1, x0, x1) for y0, y1 in rows for x0, x1 in cols]

    def _infer(self, left: np.ndarray, right: np.ndarray, want_right: bool) -> tuple[np.ndarray, np.ndarray | None]:
        lt = torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1)))[None].to(self.device, torch.float32)
        rt = torch.from_numpy(np.ascontiguousarray(right.transpose(2, 0, 1)))[None].to(self.device, torch.float32)
        with torch.inference_mode():
            d_left = self.model(lt, rt).disparity[0, 0].float().cpu().numpy()
            d_right = self.model.predict_right(lt, rt).disparity[0, 0].float().cpu().numpy() if want_right else None
        return d_left, d_right

    def run(self, left, right, *, accumulate: Callable[[str, int, int, int, int, np.ndarray, np.ndarray], None],
            want_right: bool = False, left_nodata: float | None = None, right_nodata: float | None = None) -> None:
        """Predict every tile and hand ``(view, y0, y1, x0, x1, weighted_disp, weights)`` to ``accumulate``."""
        h, w = left.shape[:2]
        if tuple(right.shape[:2]) != (h, w):
            raise RsadaptError(f"left and right images differ in size: {h}x{w} vs {right.shape[0]}x{right.shape[1]}")
        if left.shape[2] != right.shape[2]:
            raise RsadaptError(f"left and right images differ in band count: {left.shape[2]} vs {right.shape[2]}")
        norm = None
        if _uses_image_normalization(self.model):
            norm = _SceneNorm(scene_band_stats(left), scene_band_stats(right))
        windows = self.windows(h, w)
        check_cost_volume(self.model, max(y1 - y0 for y0, y1, _, _ in windows),
                          max(x1 - x0 for _, _, x0, x1 in windows), self.device, what="tile")
        bypass = _bypassed_normalizer(self.model) if norm is not None else contextlib.nullcontext()
        from tqdm.auto import tqdm

        disable = (not _stderr_is_tty()) if self.progress is None else (not self.progress)
        with bypass, tqdm(total=len(windows), desc="tiles", unit="tile", disable=disable) as bar:
            for y0, y1, x0, x1 in windows:
                lw = finite_or_zero(np.asarray(left.read_window(y0, y1, x0, x1)).reshape(y1 - y0, x1 - x0, -1)
                                    .astype(np.float32))
                if not data_mask(lw, left_nodata).any():
                    bar.update(1)
                    continue  # a tile of nodata: its pixels are nodata in the output anyway
                rw = finite_or_zero(np.asarray(right.read_window(y0, y1, x0, x1)).reshape(y1 - y0, x1 - x0, -1)
                                    .astype(np.float32))
                if norm is not None:
                    lw, rw = _zscore(lw, norm.left), _zscore(rw, norm.right)
                d_left, d_right = self._infer(lw, rw, want_right)
                wts = blend_weights(y1 - y0, x1 - x0, self.overlap, top=y0 > 0, bottom=y1 < h, left=x0 > 0,
                                    right=x1 < w, ramp=self.ramp)
                accumulate("left", y0, y1, x0, x1, d_left * wts, wts)
                if d_right is not None:
                    accumulate("right", y0, y1, x0, x1, d_right * wts, wts)
                bar.update(1)

    def predict_arrays(self, left: np.ndarray, right: np.ndarray, *, want_right: bool = False,
                       nodata: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """In-memory tiling of H×W×C arrays (evaluation of large test images): ``(d_left, d_right)``,
        float32 H×W with NaN where the view holds no data."""
        lr, rr = ArrayRaster(left), ArrayRaster(right)
        h, w = lr.shape[:2]
        acc = {"left": np.zeros((h, w), np.float32), "right": np.zeros((h, w), np.float32) if want_right else None}
        wsum = np.zeros((h, w), np.float32)

        def accumulate(view, y0, y1, x0, x1, weighted, weights):
            acc[view][y0:y1, x0:x1] += weighted
            if view == "left":
                wsum[y0:y1, x0:x1] += weights

        self.run(lr, rr, accumulate=accumulate, want_right=want_right, left_nodata=nodata, right_nodata=nodata)
        out = []
        for view, raster in (("left", lr), ("right", rr)):
            if acc[view] is None:
                out.append(None)
                continue
            with np.errstate(invalid="ignore", divide="ignore"):
                d = acc[view] / wsum
            d[(wsum <= 0) | ~data_mask(raster.array, nodata)] = np.nan
            out.append(d)
        return out[0], out[1]


def _stderr_is_tty() -> bool:
    import sys

    return bool(getattr(sys.stderr, "isatty", lambda: False)())


def __getattr__(name: str):
    """``predict_scene`` / ``predict_batch`` (scene file I/O, :mod:`rsadapt.predict_scene`) on first use,
    so either module can be imported first."""
    if name in ("predict_scene", "predict_batch", "batch_pairs"):
        from . import predict_scene as scene_io

        return getattr(scene_io, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["TiledPredictor", "ArrayRaster", "tile_starts", "blend_weights", "data_mask", "scene_band_stats",
           "finite_or_zero", "count_nonfinite", "check_tiling", "check_cost_volume", "cost_volume_bytes",
           "model_divisor", "border_reach", "overlap_for_reach", "predict_scene", "predict_batch", "DEFAULT_TILE", "DEFAULT_OVERLAP", "OUTPUT_NODATA"]


# -- ``rsadapt.predict(model, left, right)`` ---------------------------------------------------------------
# This module is also the numpy API's entry point: ``rsadapt.predict`` is this module (an import of
# ``rsadapt.predict`` would replace any function of that name on the package), made callable.
import sys as _sys  # noqa: E402
import types as _types  # noqa: E402


class _CallableModule(_types.ModuleType):
    def __call__(self, model, left, right, **kwargs):
        """``rsadapt.predict(model, left, right, *, tta=None, ...)``: see :func:`rsadapt.numpy_api.predict`."""
        from .numpy_api import predict as _predict

        return _predict(model, left, right, **kwargs)


def _signature():
    import inspect

    from .numpy_api import predict as _predict

    return inspect.signature(_predict)


_sys.modules[__name__].__class__ = _CallableModule
__signature__ = _signature()
