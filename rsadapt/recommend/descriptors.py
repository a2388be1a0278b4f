"""Label-free descriptors of a stereo domain, one vector per image crop and group.

Groups (each a fixed-length vector per crop, so two datasets of any size and band count compare):

- ``radiometry``: band statistics as a per-image normalised network sees them: the z-scored quantiles
  of the gray level, the contrast, the band spread and the number of bands;
- ``gradient``: quantiles of the log gradient magnitude of the z-scored gray image and the structure
  tensor's coherence (how rectilinear the scene is);
- ``spectrum``: the radially averaged log power spectrum of the z-scored gray image in log-spaced
  frequency bands (texture scale, blur, noise floor);
- ``objects``: granulometry (pattern spectrum of openings by squares of growing size) of two
  height-like maps: the SGBM disparity (elevated objects) and the gray image (bright objects) — the
  object-size distribution without any segmentation;
- ``disparity``: the SGBM disparity range (2nd / 50th / 98th percentiles, spread, share of
  left-right-consistent pixels) in the pixels the networks see.

SGBM is :func:`rsadapt.classic.sgbm` (the signed convention, left-right checked, holes filled).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

IMAGE_GROUPS = ("radiometry", "gradient", "spectrum", "objects", "disparity")
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
SPECTRUM_BINS = 10
GRANULES = (3, 5, 9, 17, 33)  # square structuring elements (px)
DEFAULT_SEARCH_RANGE = (-64, 64)


def gray_fraction(image_hwc: np.ndarray, bit_depth: int) -> np.ndarray:
    """H×W gray (band mean) as a fraction of full scale; non-finite pixels as 0."""
    arr = np.nan_to_num(np.asarray(image_hwc, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if arr.ndim == 2:
        arr = arr[..., None]
    return arr.mean(axis=2) / float(2 ** int(bit_depth) - 1)


def data_pixels(image_hwc: np.ndarray) -> np.ndarray | None:
    """H×W bool of the pixels that hold data (every band finite, not all bands 0), or None when every pixel
    does: nodata (NaN, a declared value the dataset reader zeroed, black borders) enters no statistic."""
    arr = np.asarray(image_hwc)
    arr = arr[..., None] if arr.ndim == 2 else arr
    data = np.any(arr != 0, axis=2)
    if np.issubdtype(arr.dtype, np.floating):
        data &= np.all(np.isfinite(arr), axis=2)
    return None if data.all() else data


def _zscore(gray: np.ndarray, data: np.ndarray | None = None) -> np.ndarray:
    """``gray`` z-scored by the mean / std of its ``data`` pixels (all when None); nodata pixels at 0."""
    if data is None:
        std = float(gray.std())
        return (gray - float(gray.mean())) / (std if std > 1e-12 else 1.0)
    values = gray[data]
    if values.size == 0:
        return np.zeros_like(gray)
    std = float(values.std())
    return np.where(data, (gray - float(values.mean())) / (std if std > 1e-12 else 1.0), 0).astype(gray.dtype)


def radiometry(image_hwc: np.ndarray, bit_depth: int) -> np.ndarray:
    """Band statistics as the networks see them: rsadapt's models normalise each image (z-score), so the
    absolute level and gain of a sensor are removed; what remains is the shape of the gray-level
    distribution (its z-scored quantiles), the contrast (std / mean), the band spread relative to the
    mean (how coloured the scene is) and the band count — over the pixels that hold data."""
    data = data_pixels(image_hwc)
    arr = np.nan_to_num(np.asarray(image_hwc, np.float64))
    arr = arr[..., None] if arr.ndim == 2 else arr
    if data is not None and data.any():
        arr = arr[data][None]  # 1×N×C: the data pixels only
    gray = arr.mean(axis=2)
    mean, std = float(gray.mean()), float(gray.std())
    z = (np.quantile(gray, QUANTILES) - mean) / std if std > 1e-12 else np.zeros(len(QUANTILES))
    scale = mean if mean > 1e-12 else 1.0
    return np.array([*z, std / scale, float(arr.std(axis=2).mean()) / scale, float(arr.shape[2])], np.float64)


def _inner(data: np.ndarray | None) -> np.ndarray | None:
    """``data`` without its 1-px rim (a 3×3 Sobel there sees the jump to nodata); None when all are data."""
    if data is None:
        return None
    inner = cv2.erode(data.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) > 0
    return inner if inner.any() else data


def gradient(gray: np.ndarray, data: np.ndarray | None = None) -> np.ndarray:
    """Quantiles of the log gradient magnitude and the mean coherence, over the ``data`` pixels (all when
    None) away from the nodata rim."""
    z = _zscore(gray.astype(np.float32), data)
    gx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.log10(np.hypot(gx, gy) + 1e-3)
    # coherence of the structure tensor averaged over 7×7 windows: 1 for straight edges, 0 for isotropic
    jxx, jyy, jxy = (cv2.GaussianBlur(a, (7, 7), 0) for a in (gx * gx, gy * gy, gx * gy))
    lam = np.sqrt((jxx - jyy) ** 2 + 4 * jxy ** 2)
    coherence_map = lam / (jxx + jyy + 1e-6)
    inner = _inner(data)
    if inner is not None and inner.any():
        mag, coherence_map = mag[inner], coherence_map[inner]
    coherence = float(coherence_map.mean())
    return np.array([*np.quantile(mag, QUANTILES), coherence], np.float64)


def power_spectrum(gray: np.ndarray, bins: int = SPECTRUM_BINS, data: np.ndarray | None = None) -> np.ndarray:
    """log10 mean power of the Hann-windowed z-scored image in ``bins`` log-spaced radial frequency bands
    from 1/64 to 1/2 cycle per pixel (z-scored over the ``data`` pixels, nodata at the mean)."""
    z = _zscore(gray.astype(np.float64), data)
    h, w = z.shape
    window = np.outer(np.hanning(h), np.hanning(w))
    power = np.abs(np.fft.fftshift(np.fft.fft2(z * window))) ** 2 / (window ** 2).sum()
    fy = np.fft.fftshift(np.fft.fftfreq(h))[:, None]
    fx = np.fft.fftshift(np.fft.fftfreq(w))[None]
    radius = np.hypot(fy, fx)
    edges = np.geomspace(1 / 64, 0.5, bins + 1)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        ring = (radius >= lo) & (radius < hi)
        out.append(math.log10(float(power[ring].mean()) + 1e-12) if ring.any() else 0.0)
    return np.array(out, np.float64)


def granulometry(field: np.ndarray, sizes=GRANULES) -> np.ndarray:
    """Pattern spectrum: the share of the field's volume (above its minimum) removed by openings with
    squares of each size in turn, plus the share left after the largest. Sums to 1."""
    f = np.asarray(field, np.float32)
    f = np.nan_to_num(f - np.nanmin(f) if np.isfinite(f).any() else np.zeros_like(f))
    volumes = [float(f.sum())]
    for s in sizes:
        opened = cv2.morphologyEx(f, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, (s, s)))
        volumes.append(float(opened.sum()))
    total = volumes[0]
    if total <= 1e-9:
        return np.r_[np.zeros(len(sizes)), 1.0]
    removed = [(a - b) / total for a, b in zip(volumes[:-1], volumes[1:])]
    return np.array([*removed, volumes[-1] / total], np.float64)


def sgbm_disparity(left_hwc, right_hwc, bit_depth: int, search_range) -> tuple[np.ndarray, np.ndarray]:
    """SGBM over ``search_range`` on the pair padded by the range's reach on both sides (mirrored), so
    that the columns OpenCV leaves unmatched at the image border are padding: a crop as narrow as the
    search range still gets a disparity everywhere."""
    from ..classic import sgbm

    pad = int(max(abs(search_range[0]), abs(search_range[1])))
    l = cv2.copyMakeBorder(np.ascontiguousarray(left_hwc, np.float32), 0, 0, pad, pad, cv2.BORDER_REFLECT)
    r = cv2.copyMakeBorder(np.ascontiguousarray(right_hwc, np.float32), 0, 0, pad, pad, cv2.BORDER_REFLECT)
    l, r = (a[..., None] if a.ndim == 2 else a for a in (l, r))
    disp, valid = sgbm(l, r, search_range, bit_depth=bit_depth, fill=True)
    w = left_hwc.shape[1]
    return disp[:, pad:pad + w], valid[:, pad:pad + w]


def disparity_range(disp: np.ndarray, valid: np.ndarray, data: np.ndarray | None = None) -> np.ndarray:
    """Percentiles of the consistent disparities and their share, over the ``data`` pixels (all when None)."""
    if data is not None and data.any():
        disp, valid = disp[data], valid[data]
    share = float(valid.mean())
    values = disp[valid & np.isfinite(disp)]
    if values.size < 16:
        values = disp[np.isfinite(disp)]
    if values.size == 0:
        return np.array([0.0, 0.0, 0.0, 0.0, share])
    p2, p50, p98 = np.percentile(values, (2, 50, 98))
    return np.array([p2, p50, p98, p98 - p2, share], np.float64)


def crop_descriptors(left_hwc: np.ndarray, right_hwc: np.ndarray, bit_depth: int, *,
                     search_range=DEFAULT_SEARCH_RANGE) -> dict[str, np.ndarray]:
    """Every image group of one crop (left H×W×C, right H×W×C raw band values)."""
    gray = gray_fraction(left_hwc, bit_depth).astype(np.float32)
    data = data_pixels(left_hwc)
    disp, valid = sgbm_disparity(left_hwc, right_hwc, bit_depth, search_range)
    return {
        "radiometry": radiometry(left_hwc, bit_depth),
        "gradient": gradient(gray, data),
        "spectrum": power_spectrum(gray, data=data),
        "objects": np.r_[granulometry(disp), granulometry(gray)],
        "disparity": disparity_range(disp, valid, data),
    }
