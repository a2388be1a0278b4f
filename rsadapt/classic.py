"""Classical stereo pieces used beside the networks: OpenCV SGBM in the signed convention, the
left-right consistency check, hole filling, and a label-free estimate of the residual vertical
parallax of an epipolar pair.

All disparities follow rsadapt's convention: a left pixel at column x is at x − d in the right image;
the right-view disparity d_r says a right pixel at x is at x + d_r in the left image.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .errors import RsadaptError


def to_gray_u8(image: np.ndarray, bit_depth: int | None = 8) -> np.ndarray:
    """H×W×C (any dtype) → H×W uint8 gray (RGB → luma, else the band mean), scaled by the bit depth, or
    with ``bit_depth=None`` by the image's own 0.5–99.5 % range (values already normalised, e.g. z-scores)."""
    arr = np.nan_to_num(np.asarray(image, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if arr.ndim == 2:
        arr = arr[..., None]
    if bit_depth is None:
        has_data = np.any(arr != 0, axis=2)  # nodata pixels (all bands 0) do not enter the percentiles
        values = arr if has_data.all() else arr[has_data]
        lo, hi = np.percentile(values, (0.5, 99.5)) if values.size else (0.0, 1.0)
        arr = ((arr - np.float32(lo)) * np.float32(255.0 / max(float(hi - lo), 1e-6))).astype(np.float32)
    else:
        arr = arr * (255.0 / float(2 ** bit_depth - 1))
    arr = np.clip(arr, 0, 255)
    gray = cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY) if arr.shape[2] == 3 else arr.mean(axis=2)
    return np.rint(gray).astype(np.uint8)


def _sgbm(left: np.ndarray, right: np.ndarray, dmin: int, dmax: int, block: int, p1: int, p2: int,
          uniqueness: int, mode: int) -> np.ndarray:
    num = int(math.ceil((dmax - dmin) / 16.0) * 16)
    matcher = cv2.StereoSGBM_create(minDisparity=int(dmin), numDisparities=num, blockSize=block,
                                    P1=p1 * block * block, P2=p2 * block * block, uniquenessRatio=uniqueness,
                                    speckleWindowSize=0, speckleRange=0, disp12MaxDiff=-1, mode=mode)
    raw = matcher.compute(left, right).astype(np.float32) / 16.0
    raw[raw < dmin] = np.nan
    raw[raw >= dmax] = np.nan
    return raw


def lr_check(d_left: np.ndarray, d_right: np.ndarray, threshold: float = 1.0) -> np.ndarray:
    """True where d_l(x) ≈ d_r(x − d_l(x)) within ``threshold`` px (nearest right column)."""
    h, w = d_left.shape
    cols = np.arange(w)[None].repeat(h, 0)
    xr = np.rint(cols - np.nan_to_num(d_left, nan=1e9)).astype(np.int64)
    inside = (xr >= 0) & (xr < w) & np.isfinite(d_left)
    rows = np.arange(h)[:, None].repeat(w, 1)
    back = np.full((h, w), np.nan, np.float32)
    back[inside] = d_right[rows[inside], xr[inside]]
    return inside & (np.abs(back - d_left) <= threshold)


def fill_holes(disp: np.ndarray, valid: np.ndarray | None = None, median: int = 5) -> np.ndarray:
    """Invalid pixels take the smaller (lower surface: occlusions are background) of the nearest valid
    values to their left and right on the row; a median filter then removes isolated mismatches."""
    d = np.asarray(disp, np.float32).copy()
    ok = np.isfinite(d) if valid is None else (valid & np.isfinite(d))
    h, w = d.shape
    idx = np.where(ok, np.arange(w)[None], -1)
    left_idx = np.maximum.accumulate(idx, axis=1)
    idx_r = np.where(ok, np.arange(w)[None], w)
    right_idx = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None].repeat(w, 1)
    lv = np.where(left_idx >= 0, d[rows, np.clip(left_idx, 0, w - 1)], np.nan)
    rv = np.where(right_idx < w, d[rows, np.clip(right_idx, 0, w - 1)], np.nan)
    fill = np.fmin(lv, rv)
    out = np.where(ok, d, fill)
    if np.isnan(out).any():  # rows with no valid pixel at all
        out = np.where(np.isnan(out), np.nanmedian(out) if np.isfinite(out).any() else 0.0, out)
    if median and median > 1:
        out = cv2.medianBlur(out.astype(np.float32), median)
    return out.astype(np.float32)


SGBM_DEFAULTS = {"block": 5, "p1": 8, "p2": 32, "uniqueness": 10, "mode": "hh", "lr_threshold": 1.0, "median": 5}
_MODES = {"hh": cv2.STEREO_SGBM_MODE_HH, "sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh4": cv2.STEREO_SGBM_MODE_HH4}


def sgbm(left: np.ndarray, right: np.ndarray, disp_range, *, bit_depth: int = 8, fill: bool = True,
         **params) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SGBM over the signed ``disp_range`` with a left-right check and (by default) hole filling.

    Returns (disparity, valid): ``valid`` marks pixels that passed the check; with ``fill=False`` the
    others are NaN."""
    unknown = set(params) - set(SGBM_DEFAULTS)
    if unknown:
        raise RsadaptError(f"sgbm: unknown parameter(s) {', '.join(sorted(unknown))}")
    p = {**SGBM_DEFAULTS, **params}
    if p["mode"] not in _MODES:
        raise RsadaptError(f"sgbm: mode={p['mode']!r} must be one of {', '.join(_MODES)}")
    dmin, dmax = int(math.floor(disp_range[0])), int(math.ceil(disp_range[1]))
    l8, r8 = to_gray_u8(left, bit_depth), to_gray_u8(right, bit_depth)
    args = (p["block"], p["p1"], p["p2"], p["uniqueness"], _MODES[p["mode"]])
    d_left = _sgbm(l8, r8, dmin, dmax, *args)
    # right view: mirror both images and swap them; the mirrored problem's disparity is d_r
    d_right = _sgbm(np.ascontiguousarray(r8[:, ::-1]), np.ascontiguousarray(l8[:, ::-1]), dmin, dmax, *args)[:, ::-1]
    valid = lr_check(d_left, np.ascontiguousarray(d_right), p["lr_threshold"])
    if not fill:
        return np.where(valid, d_left, np.nan).astype(np.float32), valid
    return fill_holes(d_left, valid, p["median"]), valid


# -- residual vertical parallax ------------------------------------------------------------------------
def census(gray: np.ndarray, radius: int = 3) -> np.ndarray:
    """(2r+1)² − 1 census bits per pixel as a H×W×K bool array."""
    g = gray.astype(np.float32)
    pad = np.pad(g, radius, mode="edge")
    h, w = g.shape
    bits = [pad[radius + dy:radius + dy + h, radius + dx:radius + dx + w] < g
            for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1) if dy or dx]
    return np.stack(bits, axis=-1)


def vertical_offset(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, *, search: float = 2.0,
                    step: float = 0.25, bit_depth: int | None = 8, radius: int = 3,
                    max_size: int | None = None, offsets=None) -> tuple[float, dict[float, float]]:
    """The vertical shift dy (rows; the right image's content sits dy rows lower) that minimises the mean
    census Hamming distance between the left image and the right image sampled at (x − d, y + dy) under
    ``disparity`` (a prediction or a ground truth; NaN ignored). Returns (best dy, {dy: cost}).
    ``max_size`` measures on a central window of at most that many rows and columns (faster);
    ``offsets`` replaces the ``[-search, search]`` grid by the given shifts."""
    if max_size is not None and max(disparity.shape) > max_size:
        h0, w0 = disparity.shape
        t, l0 = max(0, (h0 - max_size) // 2), max(0, (w0 - max_size) // 2)
        window = (slice(t, t + max_size), slice(l0, l0 + max_size))
        left, disparity = left[window], disparity[window]
        right = right[window]  # same rows: |dy| ≪ the window; columns: x − d stays mostly inside
    l8 = to_gray_u8(left, bit_depth).astype(np.float32)
    r8 = to_gray_u8(right, bit_depth).astype(np.float32)
    h, w = l8.shape
    cl = census(l8, radius)
    d = np.asarray(disparity, np.float32)
    ok = np.isfinite(d)
    xs = np.arange(w, dtype=np.float32)[None].repeat(h, 0) - np.nan_to_num(d)
    costs: dict[float, float] = {}
    grid = np.arange(-search, search + 1e-6, step) if offsets is None else np.asarray(list(offsets), np.float64)
    for dy in grid:
        ys = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1) + np.float32(dy)
        warped = cv2.remap(r8, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cr = census(warped, radius)
        inside = ok & (xs >= 0) & (xs <= w - 1)
        inside[:radius + 3], inside[-radius - 3:] = False, False
        costs[round(float(dy), 4)] = float((cl[inside] != cr[inside]).mean())
    best = min(costs, key=costs.get)
    return best, costs


def estimate_vertical_offset(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, *, search: float = 3.0,
                             bit_depth: int | None = 8, max_size: int | None = 512) -> float:
    """Coarse (0.5 row) then fine (0.125 row) search of :func:`vertical_offset`."""
    coarse, _ = vertical_offset(left, right, disparity, search=search, step=0.5, bit_depth=bit_depth,
                                max_size=max_size)
    best, _ = vertical_offset(left, right, disparity, bit_depth=bit_depth, max_size=max_size,
                              offsets=np.arange(coarse - 0.375, coarse + 0.376, 0.125))
    return best
