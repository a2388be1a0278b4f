"""Confidence and validity of a disparity map, from the left-right check and the network's own confidence.

Both are computed row by row from the blended left and right-view disparities (mirror convention: the
right pixel at x is at x + d_r in the left, so a consistent pair has d_l(x) ≈ d_r(x − d_l(x))), which
lets a tiled scene compute them band by band.

Validity is a uint8 bitmask in the spirit of Pandora's validity mask; 0 means valid:

=====  ================  ==============================================================================
bit    name              set where
=====  ================  ==============================================================================
1      NODATA            the left pixel holds no data (all bands 0, the nodata value, NaN / Inf), or its
                         match x − d_l lands on a right pixel that holds none
2      OUT_OF_RANGE      d_l lies outside the span of candidates the model searched, [dmin, dmax − 1]
                         (the true disparity is probably outside ``--disp-range``)
4      LR_INCONSISTENT   |d_l(x) − d_r(x − d_l(x))| > ``threshold`` px, and some right pixel does map onto x
                         (a mismatch: the pixel is visible in the right view but the two views disagree)
8      OCCLUDED          the left-right check fails and no right pixel maps onto x (x_r + d_r(x_r) of no right
                         pixel falls less than a pixel from x), or the match x − d_l falls outside the right
                         image: the pixel is not seen in the right view
=====  ================  ==============================================================================

Confidence is a float32 in [0, 1]: ``1 / (1 + e)`` with ``e`` the left-right error in px (so at most
1 / (1 + threshold) on LR_INCONSISTENT pixels; 0 on OCCLUDED ones and where the match is nodata; NaN where
the left pixel is), multiplied by the network's own confidence where it has
one (:func:`rsadapt.predict.tiling.network_confidence`).
"""
from __future__ import annotations

import numpy as np

NODATA = 1
OUT_OF_RANGE = 2
LR_INCONSISTENT = 4
OCCLUDED = 8
BITS = {"nodata": NODATA, "out_of_range": OUT_OF_RANGE, "lr_inconsistent": LR_INCONSISTENT, "occluded": OCCLUDED}
DEFAULT_LR_THRESHOLD = 1.0


def _sample_rows(values: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """``values[y, pos[y, x]]`` by linear interpolation along each row (``pos`` clipped to the row)."""
    h, w = values.shape
    p = np.clip(pos, 0.0, w - 1.0)
    x0 = np.floor(p).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    t = (p - x0).astype(np.float32)
    rows = np.arange(h)[:, None]
    a, b = values[rows, x0], values[rows, x1]
    out = a * (1 - t) + b * t
    # next to a NaN (nodata) neighbour, take the nearest column rather than lose the sample
    near = np.where(t < 0.5, a, b)
    return np.where(np.isfinite(out), out, near)


def seen_from_right(d_right: np.ndarray, right_valid: np.ndarray) -> np.ndarray:
    """H×W bool over the left image: True where some right pixel lands (x_r + d_r(x_r) less than a pixel away)."""
    h, w = d_right.shape
    target = np.arange(w, dtype=np.float64)[None] + d_right.astype(np.float64)
    ok = right_valid & np.isfinite(target)
    seen = np.zeros((h, w + 2), bool)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))[ok]
    landing = target[ok]
    base = np.floor(landing).astype(np.int64)
    # the left columns less than a pixel from the landing point: floor, and floor + 1 unless it lands exactly
    for col, use in ((base, np.ones(base.shape, bool)), (base + 1, landing > base)):
        inside = use & (col >= 0) & (col < w)
        seen[rows[inside], col[inside]] = True
    return seen[:, :w]


def lr_products(d_left: np.ndarray, d_right: np.ndarray, left_valid: np.ndarray, right_valid: np.ndarray, *,
                disp_range=None, network_confidence: np.ndarray | None = None,
                threshold: float = DEFAULT_LR_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """``(validity, confidence)`` of rows of a left disparity map: a uint8 bitmask (module docstring) and a
    float32 confidence in [0, 1] (NaN where the left pixel holds no data).

    ``d_left`` / ``d_right``: H×W float32 left and right-view disparities (NaN or anything where the view
    has no data); ``left_valid`` / ``right_valid``: H×W bool, the pixels holding data; ``disp_range``: the
    model's ``(dmin, dmax)`` (no OUT_OF_RANGE bit without it)."""
    h, w = d_left.shape
    left_valid = left_valid & np.isfinite(d_left)
    right_valid = right_valid & np.isfinite(d_right)
    dl = np.where(left_valid, d_left, 0.0).astype(np.float32)
    dr = np.where(right_valid, d_right, np.nan).astype(np.float32)
    pos = np.arange(w, dtype=np.float32)[None] - dl
    inside = (pos > -0.5) & (pos < w - 0.5)
    match_col = np.clip(np.rint(pos), 0, w - 1).astype(np.int64)
    match_has_data = right_valid[np.arange(h)[:, None], match_col]
    back = _sample_rows(dr, pos)
    error = np.abs(back - dl)
    checked = left_valid & inside & match_has_data & np.isfinite(error)
    consistent = checked & (error <= threshold)
    seen = seen_from_right(dr, right_valid)

    validity = np.zeros((h, w), np.uint8)
    validity[~left_valid | (inside & ~match_has_data)] |= NODATA
    if disp_range is not None:
        dmin, dmax = (float(v) for v in disp_range)
        validity[left_valid & ((dl < dmin) | (dl > dmax - 1))] |= OUT_OF_RANGE
    failed = left_valid & ~consistent & ~(inside & ~match_has_data)
    occluded = failed & (~inside | ~seen)
    validity[failed & ~occluded] |= LR_INCONSISTENT
    validity[occluded] |= OCCLUDED

    confidence = np.where(checked & ~occluded, 1.0 / (1.0 + np.where(checked, error, 0.0)), 0.0).astype(np.float32)
    if network_confidence is not None:
        confidence *= np.clip(np.nan_to_num(network_confidence, nan=0.0), 0.0, 1.0).astype(np.float32)
    confidence[~left_valid] = np.nan
    return validity, confidence

