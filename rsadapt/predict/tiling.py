"""Tiled inference with feathered blending: :class:`TiledPredictor` runs a stereo model window by window
over a raster (an open file or an in-memory array) and hands each window's weighted prediction to an
accumulator.

Tiles are blended with the weights of :mod:`rsadapt.predict.geometry` (zero where a tile saw its own
border), which makes the result match a whole-image run of the same model when 3/8 · overlap exceeds the
reach of a tile border. This class's fixed default of 128 px keeps 48 px: enough for compact networks (the
2048² test model matches the whole image within 0.05 px). Networks with a deep 1/16-scale cost aggregation
reach further (hmsmnet_tiny: a 10-σ impulse still moves the output by 0.01 px 90 px away), which is why
``rsadapt predict``, :func:`rsadapt.predict.predict_scene` and ``rsadapt.predict`` default to
``overlap="auto"`` (:func:`rsadapt.predict.geometry.resolve_overlap`: the reach measured on the model).
A network with a *global* operation (HMSMNet's squeeze-excitation fusion averages over the whole image)
can never be tiled exactly; ``auto`` then takes half a tile (hmsmnet_lite.synth on a 1536² scene in
1024 px tiles: mean |tiled − whole| 0.043 px with 128 px, 0.036 px with auto's 512 px; largest 3.4 px
and 0.50 px).

Per-image normalisation (``"image"`` cards) is computed over the **scene**, not per tile — otherwise each
tile would get its own gain/offset and the seams would show; the tiles are z-scored with the scene's
per-band statistics and the model's own normaliser is bypassed for the run.
"""
from __future__ import annotations

import contextlib
import math
import sys
import threading
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
import torch

from ..errors import RsadaptError
from ..utils import MEMORY_LIMIT_ENV, memory_limit  # noqa: F401  (MEMORY_LIMIT_ENV re-exported)
from .accumulate import VIEWS, BandSums, blended
from .geometry import (DEFAULT_OVERLAP, DEFAULT_TILE, RAMPS, blend_weights, check_tiling, model_divisor, row_bands,
                       tile_starts)

OUTPUT_NODATA = -999.0
PREFETCH_TILES = 2  # tiles read ahead of the network (0: read each tile when its turn comes)

Accumulate = Callable[[str, int, int, int, int, np.ndarray, np.ndarray], None]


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


def read_rows(raster, y0: int, y1: int) -> np.ndarray:
    """Rows ``[y0, y1)`` of a raster as an H×W×C array."""
    w = raster.shape[1]
    return np.asarray(raster.read_window(y0, y1, 0, w)).reshape(y1 - y0, w, -1)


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


def finite_or_zero(window: np.ndarray, nodata: float | None = None) -> np.ndarray:
    """``window`` (H×W×C) with every pixel that has a NaN / Inf band, or every band equal to ``nodata``,
    set to 0 in all bands: such a pixel is nodata, like a black-border one (the network never sees the
    value, which would spread over the whole prediction through convolutions and enter the per-image
    statistics of the normalisation)."""
    bad = ~np.all(np.isfinite(window), axis=-1) if np.issubdtype(window.dtype, np.floating) else None
    if nodata is not None and math.isfinite(float(nodata)) and float(nodata) != 0.0:
        declared = np.all(window == nodata, axis=-1)
        bad = declared if bad is None else bad | declared
    if bad is not None and bad.any():
        window = window.copy() if not window.flags.writeable else window
        window[bad] = 0
    return window


def count_nonfinite(raster, rows: int = 512) -> int:
    """Pixels of a raster with a NaN / Inf band (0 for integer rasters), streamed in row bands."""
    if not np.issubdtype(np.dtype(raster.dtype), np.floating):
        return 0
    bad = 0
    for y0, y1 in row_bands(raster.shape[0], rows):
        bad += int(np.count_nonzero(~np.all(np.isfinite(read_rows(raster, y0, y1)), axis=-1)))
    return bad


def band_sums(raster, bands, nodata: float | None = None) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Per row band ((y0, y1) pairs), ``(count, per-band sum, per-band sum of squares)`` of the pixels
    that hold data (:func:`data_mask`: any non-zero band, all finite, not every band ``nodata``): the parts
    of :func:`scene_band_stats`, which processes can compute over their own rows."""
    parts = []
    for y0, y1 in bands:
        win = read_rows(raster, y0, y1)
        m = data_mask(win, nodata)
        vals = win[m].astype(np.float64)
        parts.append((int(vals.shape[0]), vals.sum(axis=0), np.square(vals).sum(axis=0)))
    return parts


def stats_from_sums(parts, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std from :func:`band_sums` parts, added in their order (the scene's row order gives the
    same numbers however many processes computed them); zeros and ones for an image without data."""
    count, total, total_sq = 0, np.zeros(channels), np.zeros(channels)
    for n, s, sq in parts:
        count, total, total_sq = count + n, total + s, total_sq + sq
    if count == 0:
        return np.zeros(channels), np.ones(channels)
    mean = total / count
    return mean, np.sqrt(np.maximum(total_sq / count - mean ** 2, 0.0))


def scene_band_stats(raster, rows: int = 512, nodata: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and std over the pixels that hold data (any non-zero band, finite, not ``nodata``) —
    exactly what ``image`` normalisation (:func:`rsadapt.adapter.image_zscore`) computes on a whole image
    once nodata pixels are zeroed (:func:`finite_or_zero`) — streamed in row bands."""
    return stats_from_sums(band_sums(raster, row_bands(raster.shape[0], rows), nodata), raster.shape[2])


# -- memory ---------------------------------------------------------------------------------------------
# A lower bound of what one disparity candidate costs per pixel of the 1/4-resolution grid the
# networks here build their finest cost volume on: 16 float32 channels (real volumes hold 2x-4x more,
# plus the aggregation's intermediates).
COST_BYTES_PER_CANDIDATE = 16 * 4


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


# -- normalisation --------------------------------------------------------------------------------------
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
    from ..adapter.normalize import InputNormalizer
    from ..card import Normalization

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


def network_confidence(out, height: int, width: int) -> np.ndarray | None:
    """H×W float32 in [0, 1] from a network's own confidence in ``StereoOutput.extras`` (eval mode), or None:
    ``"confidence"`` as is (PASMNet's refinement confidence), ``"uncertainty"`` σ px as 1 / (1 + σ)
    (CFNet's spread of the candidate distribution). A map wider than the output (the shift range strategy
    pads the left side) is cropped to its last ``width`` columns, as the disparity is."""
    extras = getattr(out, "extras", None) or {}
    for key in ("confidence", "uncertainty"):
        value = extras.get(key)
        if not isinstance(value, torch.Tensor) or value.dim() != 4 or value.shape[-2] != height \
                or value.shape[-1] < width:
            continue
        value = value[0, 0, :, value.shape[-1] - width:].float().cpu().numpy()
        if key == "uncertainty":
            value = 1.0 / (1.0 + np.maximum(value, 0.0))
        return np.clip(value, 0.0, 1.0).astype(np.float32)
    return None


def infer_views(net, left: torch.Tensor, right: torch.Tensor, *, steps=(), bit_depth: int | None = 8,
                want_right: bool = False, want_confidence: bool = False) -> dict[str, np.ndarray]:
    """``{"left"[, "confidence"][, "right"]}`` H×W float32 maps of one 1×C×H×W pair (a whole image or a
    tile): the left view through the test-time ``steps`` when given, else plain; the network's own
    confidence (of the plain pass) and the right view when asked."""
    views: dict[str, np.ndarray] = {}
    if steps:
        from ..tta import predict_with_tta

        views["left"] = predict_with_tta(net, left, right, steps, bit_depth=bit_depth)[0, 0].float().cpu().numpy()
    with torch.inference_mode():
        if not steps or want_confidence:
            out = net(left, right)
            views.setdefault("left", out.disparity[0, 0].float().cpu().numpy())
            if want_confidence:
                conf = network_confidence(out, *views["left"].shape)
                if conf is not None:
                    views["confidence"] = conf
        if want_right:
            views["right"] = net.predict_right(left, right).disparity[0, 0].float().cpu().numpy()
    return views


# -- the tiler ------------------------------------------------------------------------------------------
class TiledPredictor:
    """Run a stereo model over scenes of any size, tile by tile (see the module docstring).

    ``model`` is a :class:`rsadapt.adapter.SatelliteModel` (or any module with the same
    ``forward(left_raw, right_raw) -> StereoOutput`` and, for the right view, ``predict_right``).
    ``align`` defaults to the network's divisor.
    """

    def __init__(self, model, *, tile: int = DEFAULT_TILE, overlap: int = DEFAULT_OVERLAP, ramp: str = "linear",
                 device: str | torch.device | None = None, align: int | None = None, progress: bool | None = None,
                 tta=()):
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
        # test-time steps (rsadapt.tta) per tile: valign finds each tile's own vertical offset, which on a
        # large scene varies from tile to tile; the census runs on each tile's own range (the tiles may be
        # z-scored by the scene statistics already)
        from ..tta import parse_steps

        self.tta = parse_steps(",".join(tta) if isinstance(tta, (list, tuple)) else tta)
        self.device = torch.device(device) if device is not None else next(
            (p.device for p in model.parameters()), torch.device("cpu"))
        self.progress = progress
        # read and prepare the next tiles in a thread while the network runs on this one (decoding and
        # numpy release the GIL): the reads no longer leave the cores torch uses idle
        self.prefetch = PREFETCH_TILES
        self.read_lock = threading.Lock()  # one reader of the rasters at a time (callbacks read rows too)

    def tile_rows(self, height: int) -> list[tuple[int, int]]:
        """``(y0, y1)`` of every row of tiles."""
        return tile_starts(height, self.tile, self.overlap, self.align)

    def windows(self, height: int, width: int, rows: Iterable[int] | None = None) -> list[tuple[int, int, int, int]]:
        """``(y0, y1, x0, x1)`` of every tile, row-major; ``rows``: only these tile rows (indices)."""
        tile_rows = self.tile_rows(height)
        cols = tile_starts(width, self.tile, self.overlap, self.align)
        picked = range(len(tile_rows)) if rows is None else sorted(set(rows))
        return [(*tile_rows[i], x0, x1) for i in picked for x0, x1 in cols]

    def _infer(self, left: np.ndarray, right: np.ndarray, want_right: bool,
               want_confidence: bool = False) -> dict[str, np.ndarray]:
        lt = torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1)))[None].to(self.device, torch.float32)
        rt = torch.from_numpy(np.ascontiguousarray(right.transpose(2, 0, 1)))[None].to(self.device, torch.float32)
        # tiles of image-normalised models arrive z-scored by the scene: the census scales each by its range
        return infer_views(self.model, lt, rt, steps=self.tta, bit_depth=None, want_right=want_right,
                           want_confidence=want_confidence)

    def run(self, left, right, *, accumulate: Accumulate, want_right: bool = False, left_nodata: float | None = None,
            right_nodata: float | None = None, want_confidence: bool = False, rows: Iterable[int] | None = None,
            on_row_done: Callable[[int], None] | None = None, norm: _SceneNorm | None = None) -> None:
        """Predict every tile and hand ``(view, y0, y1, x0, x1, weighted, weights)`` to ``accumulate``, view
        ``"left"`` first (then ``"confidence"`` — the network's own, where it has one and ``want_confidence``
        — and ``"right"``). ``rows``: only these tile rows (see :meth:`tile_rows`), in order; ``on_row_done(i)``
        is called once tile row ``i`` is complete. ``norm``: precomputed scene statistics (``image`` cards)."""
        h, w = left.shape[:2]
        if tuple(right.shape[:2]) != (h, w):
            raise RsadaptError(f"left and right images differ in size: {h}x{w} vs {right.shape[0]}x{right.shape[1]}")
        if left.shape[2] != right.shape[2]:
            raise RsadaptError(f"left and right images differ in band count: {left.shape[2]} vs {right.shape[2]}")
        if norm is None and _uses_image_normalization(self.model):
            norm = self.scene_norm(left, right, left_nodata, right_nodata)
        tile_rows = self.tile_rows(h)
        picked = list(range(len(tile_rows))) if rows is None else sorted(set(rows))
        windows = self.windows(h, w, picked)
        if not windows:
            return
        check_cost_volume(self.model, max(y1 - y0 for y0, y1, _, _ in windows),
                          max(x1 - x0 for _, _, x0, x1 in windows), self.device, what="tile")
        bypass = _bypassed_normalizer(self.model) if norm is not None else contextlib.nullcontext()
        from tqdm.auto import tqdm

        disable = (not _stderr_is_tty()) if self.progress is None else (not self.progress)
        by_row: dict[int, list[tuple[int, int, int, int]]] = {}
        for win in windows:
            by_row.setdefault(tile_rows.index(win[:2]), []).append(win)
        order = [(index, win) for index in picked for win in by_row[index]]
        def prepare(win):
            with self.read_lock:
                return self._prepare(left, right, win, left_nodata, norm, right_nodata)

        tiles = _prefetched(order, prepare, self.prefetch)
        with bypass, tqdm(total=len(windows), desc="tiles", unit="tile", disable=disable) as bar:
            for position, ((index, (y0, y1, x0, x1)), pair) in enumerate(zip(order, tiles)):
                if pair is not None:  # None: a tile of nodata, whose pixels are nodata in the output anyway
                    views = self._infer(*pair, want_right, want_confidence)
                    wts = blend_weights(y1 - y0, x1 - x0, self.overlap, top=y0 > 0, bottom=y1 < h, left=x0 > 0,
                                        right=x1 < w, ramp=self.ramp)
                    for view, value in views.items():
                        accumulate(view, y0, y1, x0, x1, value * wts, wts)
                bar.update(1)
                if on_row_done is not None and (position + 1 == len(order) or order[position + 1][0] != index):
                    on_row_done(index)

    def scene_norm(self, left, right, left_nodata: float | None = None,
                   right_nodata: float | None = None) -> _SceneNorm | None:
        """The scene statistics ``run`` normalises tiles with (None when the card does not normalise per
        image), over each view's pixels with data (its nodata value, NaN / Inf and black borders excluded)."""
        if not _uses_image_normalization(self.model):
            return None
        return _SceneNorm(scene_band_stats(left, nodata=left_nodata), scene_band_stats(right, nodata=right_nodata))

    @staticmethod
    def _prepare(left, right, window, left_nodata, norm, right_nodata=None) -> tuple[np.ndarray, np.ndarray] | None:
        """The network's input of one window (read, nodata and NaN / Inf zeroed, z-scored), or None for a
        nodata tile."""
        y0, y1, x0, x1 = window
        lw = finite_or_zero(np.asarray(left.read_window(y0, y1, x0, x1)).reshape(y1 - y0, x1 - x0, -1)
                            .astype(np.float32), left_nodata)
        if not data_mask(lw, left_nodata).any():
            return None
        rw = finite_or_zero(np.asarray(right.read_window(y0, y1, x0, x1)).reshape(y1 - y0, x1 - x0, -1)
                            .astype(np.float32), right_nodata)
        if norm is not None:
            lw, rw = _zscore(lw, norm.left), _zscore(rw, norm.right)
        return lw, rw

    def predict_views(self, left: np.ndarray, right: np.ndarray, *, want_right: bool = False,
                      want_confidence: bool = False, nodata: float | None = None) -> dict[str, np.ndarray]:
        """In-memory tiling: ``{"left": d, "right": d_r, "confidence": c}`` (the last two when asked for and,
        for the network confidence, available), float32 H×W with NaN where the view holds no data."""
        lr, rr = ArrayRaster(left), ArrayRaster(right)
        h, w = lr.shape[:2]
        acc = BandSums(0, h, w)
        self.run(lr, rr, accumulate=acc, want_right=want_right, left_nodata=nodata, right_nodata=nodata,
                 want_confidence=want_confidence)
        sums = acc.sums()
        return {view: blended(sums.get(view), sums["weights"], data_mask((rr if view == "right" else lr).array, nodata))
                for view in VIEWS if view == "left" or view in sums}


def _prefetched(items: list, prepare: Callable, depth: int):
    """``prepare(item[1])`` of each item, in order, computed up to ``depth`` items ahead in a thread (0: inline)."""
    if depth <= 0 or len(items) < 2:
        for _, item in items:
            yield prepare(item)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="rsadapt-tiles") as pool:
        pending = [pool.submit(prepare, item) for _, item in items[:depth]]
        for k in range(len(items)):
            result = pending.pop(0).result()
            if k + depth < len(items):
                pending.append(pool.submit(prepare, items[k + depth][1]))
            yield result


def _stderr_is_tty() -> bool:
    return bool(getattr(sys.stderr, "isatty", lambda: False)())
