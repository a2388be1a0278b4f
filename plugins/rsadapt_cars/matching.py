"""What the rsadapt method does to one epipolar tile, in numpy (no CARS here; :mod:`.method` maps the result
onto CARS's datasets and Pandora's validity bits).

Signs. rsadapt: a left pixel at column x is found in the right image at column x − d. CARS (Pandora): at
x + d. So ``d_cars = −d_rsadapt`` (:func:`rsadapt_to_cars`), and a CARS range [cmin, cmax] is the rsadapt
range [−cmax, −cmin].

Ranges. A network searches the candidates [dmin, dmax − 1] of its card (half-open ``disp_range``). A tile
whose rsadapt range [a, b] is not inside them is moved there by an integer shift ``s`` of the right tile
(:func:`tile_shift`): the network reads R'(u) = R(u + s), sees d' = d + s and d = d' − s. A range wider than
the network's is refused (:class:`RangeRefused`): the network would have to guess outside what it was
trained to search.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class RangeRefused(ValueError):
    """A tile's disparity range does not fit the network's (one line, naming both)."""


def rsadapt_to_cars(disparity: np.ndarray) -> np.ndarray:
    """CARS's disparity (right x = left x + d) of an rsadapt one (right x = left x − d)."""
    return -disparity


def model_span(disp_range) -> tuple[int, int]:
    """The candidates a network with half-open ``disp_range`` [dmin, dmax) outputs: [dmin, dmax − 1]."""
    return int(disp_range[0]), int(disp_range[1]) - 1


def tile_shift(cars_min: float, cars_max: float, disp_range, *, what: str = "tile", model: str = "the model") -> int:
    """The integer shift ``s`` of the right tile that centres the tile's CARS range [cars_min, cars_max] in the
    network's candidates (0 when the range is already centred); :class:`RangeRefused` when it is wider."""
    lo, hi = model_span(disp_range)
    a, b = -float(cars_max), -float(cars_min)  # the tile's range in rsadapt's sign
    if not (math.isfinite(a) and math.isfinite(b)) or a > b:
        raise RangeRefused(f"the disparity range of {what} is [{cars_min}, {cars_max}] px: not a range")
    if b - a > hi - lo:
        raise RangeRefused(
            f"the disparity range of {what} is [{cars_min:g}, {cars_max:g}] px (CARS sign, {b - a:g} px wide), wider "
            f"than the {hi - lo} px that {model} searches ([{lo}, {hi}] in rsadapt's sign, the opposite of CARS's); "
            f"narrow CARS's range (tie_points sparse_matching disparity_bounds_estimation lower_margin / upper_margin, "
            f"or dense_matching min_elevation_offset / max_elevation_offset) or use a model with a wider range")
    s = int(round(((lo + hi) - (a + b)) / 2.0))
    # rounding may push one end out by < 1 px: pull it back in
    s = min(max(s, int(math.ceil(lo - a))), int(math.floor(hi - b)))
    return s


def shift_columns(image: np.ndarray, shift: int, fill=0) -> np.ndarray:
    """``out[:, u] = image[:, u + shift]`` along the column axis (axis 1 of H×W[×C]), ``fill`` outside."""
    out = np.full_like(image, fill)
    w = image.shape[1]
    if shift == 0:
        return image.copy()
    if abs(shift) >= w:
        return out
    if shift > 0:
        out[:, : w - shift] = image[:, shift:]
    else:
        out[:, -shift:] = image[:, : w + shift]
    return out


def network_bands(image: np.ndarray, in_chans: int) -> np.ndarray:
    """H×W×C float32 network input of a C×H×W stack of bands: as is when C is the network's band count, the
    one band replicated when the network takes more (a panchromatic band for an RGB network)."""
    stack = np.asarray(image, dtype=np.float32)
    if stack.ndim == 2:
        stack = stack[None]
    if stack.shape[0] != in_chans:
        if stack.shape[0] != 1:
            raise ValueError(f"{stack.shape[0]} bands for a network of {in_chans}")
        stack = np.repeat(stack, in_chans, axis=0)
    return np.ascontiguousarray(stack.transpose(1, 2, 0))


def pad_to(array: np.ndarray, divisor: int) -> np.ndarray:
    """``array`` (H×W[×C]) padded with zeros (nodata to rsadapt) at the bottom and right to multiples of ``divisor``."""
    h, w = array.shape[:2]
    ph, pw = (-h) % divisor, (-w) % divisor
    if not ph and not pw:
        return array
    pad = [(0, ph), (0, pw)] + [(0, 0)] * (array.ndim - 2)
    return np.pad(array, pad)


@dataclass
class TileMatch:
    """The left-view disparity of one tile in CARS's sign (NaN where the left pixel holds no data) and why
    each pixel is invalid (H×W bool maps); ``confidence`` in [0, 1] when asked for."""

    disparity: np.ndarray
    left_nodata: np.ndarray
    right_nodata: np.ndarray
    outside_tile: np.ndarray
    outside_grid: np.ndarray
    outside_model: np.ndarray
    lr_inconsistent: np.ndarray
    occluded: np.ndarray
    confidence: np.ndarray | None
    shift: int

    @property
    def valid(self) -> np.ndarray:
        bad = (self.left_nodata | self.right_nodata | self.outside_tile | self.outside_grid | self.outside_model
               | self.lr_inconsistent | self.occluded)
        return ~bad & np.isfinite(self.disparity)


def match_tile(model, left: np.ndarray, right: np.ndarray, left_valid: np.ndarray, right_valid: np.ndarray,
               grid_min: np.ndarray, grid_max: np.ndarray, *, shift: int, tta: str | None = None,
               lr_check: bool = False, confidence: bool = False, device=None, to_cars=rsadapt_to_cars) -> TileMatch:
    """Match one epipolar tile with an adapted rsadapt model.

    ``left`` / ``right``: H×W×C raw band values (the card normalises them); ``left_valid`` / ``right_valid``:
    H×W bool, the pixels holding data (others are zeroed: nodata to rsadapt); ``grid_min`` / ``grid_max``:
    CARS's per-pixel disparity interval (CARS sign); ``shift`` from :func:`tile_shift`. A match is invalid
    where the left pixel has no data, where it lands outside the tile or on a right pixel without data,
    outside the per-pixel interval or outside the network's candidates, and (``lr_check``) where the
    left-right check fails.
    """
    import rsadapt
    from rsadapt.predict import model_divisor
    from rsadapt.predict.confidence import LR_INCONSISTENT, OCCLUDED

    h, w = left.shape[:2]
    left_in = np.where(left_valid[..., None], left, 0).astype(np.float32)
    right_in = np.where(right_valid[..., None], right, 0).astype(np.float32)
    right_in = shift_columns(right_in, shift)
    divisor = max(int(model_divisor(model)), 1)
    want_confidence = bool(lr_check or confidence)
    out = rsadapt.predict(model, pad_to(left_in, divisor), pad_to(right_in, divisor), tta=tta,
                          confidence=want_confidence, device=device, max_whole_pixels=1 << 62)
    if want_confidence:
        d_net, conf, bits = out.disparity[:h, :w], out.confidence[:h, :w], out.validity[:h, :w]
    else:
        d_net, conf, bits = out[:h, :w], None, None

    lo, hi = model_span(model.disp_range)
    d_rs = d_net - np.float32(shift)
    disparity = np.asarray(to_cars(d_rs), dtype=np.float32)
    finite = np.isfinite(disparity)
    left_nodata = ~left_valid | ~finite
    outside_model = finite & ((d_net < lo) | (d_net > hi))
    outside_grid = finite & ((disparity < grid_min) | (disparity > grid_max))

    x_right = np.arange(w, dtype=np.float32)[None, :] + np.where(finite, disparity, 0)
    outside_tile = finite & ((x_right < -0.5) | (x_right > w - 0.5))
    rows = np.arange(h)[:, None]
    near = np.clip(np.floor(x_right), 0, w - 1).astype(np.int64)
    far = np.clip(np.ceil(x_right), 0, w - 1).astype(np.int64)
    right_nodata = finite & ~outside_tile & ~(right_valid[rows, near] & right_valid[rows, far])

    none = np.zeros((h, w), bool)
    lr_bad = occluded = none
    if lr_check and bits is not None:
        lr_bad = finite & ((bits & LR_INCONSISTENT) != 0)
        occluded = finite & ((bits & OCCLUDED) != 0)
    if conf is not None:
        conf = np.where(left_nodata, np.nan, conf).astype(np.float32)
    return TileMatch(disparity=disparity, left_nodata=left_nodata, right_nodata=right_nodata, outside_tile=outside_tile,
                     outside_grid=outside_grid, outside_model=outside_model, lr_inconsistent=lr_bad, occluded=occluded,
                     confidence=conf if confidence else None, shift=shift)


__all__ = ["RangeRefused", "rsadapt_to_cars", "model_span", "tile_shift", "shift_columns", "network_bands", "pad_to",
           "TileMatch", "match_tile"]
