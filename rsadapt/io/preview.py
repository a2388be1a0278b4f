"""Colourised disparity previews with a colour bar. Signed maps use a diverging colormap with symmetric
limits, so 0 (no parallax) is always the neutral middle colour and the sign reads at a glance."""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import RsadaptError
from .png import write_png

SIGNED_CMAP = "RdBu_r"
UNSIGNED_CMAP = "viridis"
_LUT_SIZE = 256


def _lut(name: str) -> np.ndarray:
    import matplotlib  # colormaps only: no figure, no backend needed

    return (matplotlib.colormaps[name](np.linspace(0.0, 1.0, _LUT_SIZE))[:, :3] * 255).round().astype(np.uint8)


def colorize(disp, *, vmin: float, vmax: float, cmap: str, nodata_color=(0, 0, 0)) -> np.ndarray:
    """H×W float → H×W×3 uint8 RGB; NaN/inf pixels get ``nodata_color``."""
    d = np.asarray(disp, dtype=np.float64)
    finite = np.isfinite(d)
    t = np.clip((np.where(finite, d, vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    rgb = _lut(cmap)[np.round(t * (_LUT_SIZE - 1)).astype(np.intp)]
    rgb[~finite] = np.asarray(nodata_color, dtype=np.uint8)
    return rgb


def _label(canvas: np.ndarray, text: str, x: int, y: int, scale: float) -> None:
    cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)


def _colour_bar(height: int, *, vmin: float, vmax: float, cmap: str, signed: bool) -> np.ndarray:
    """White panel with a vertical bar (vmax at the top) and its end / zero labels."""
    bar_w = max(10, height // 40)
    scale = float(np.clip(height / 600.0, 0.3, 0.8))
    (tw, th), _ = cv2.getTextSize(f"{-abs(vmax):.1f}", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    panel = np.full((height, 6 + bar_w + 4 + tw + 4, 3), 255, dtype=np.uint8)
    values = np.linspace(vmax, vmin, height)[:, None].repeat(bar_w, axis=1)
    panel[:, 6:6 + bar_w] = colorize(values, vmin=vmin, vmax=vmax, cmap=cmap)
    if height >= 4 * th:  # labels only where they fit
        x = 6 + bar_w + 4
        _label(panel, f"{vmax:.1f}", x, th + 1, scale)
        _label(panel, f"{vmin:.1f}", x, height - 2, scale)
        if signed:
            _label(panel, "0", x, height // 2 + th // 2, scale)
    return panel


def save_disparity_png(path, disp, *, vmax: float | None = None, nodata_color=(0, 0, 0),
                       signed: bool | None = None, colorbar: bool = True) -> np.ndarray:
    """Write a colourised preview of an H×W disparity; returns the RGB image written.

    ``signed=None`` decides from the data (any negative value → signed). Signed maps span
    ``[−vmax, vmax]`` on a diverging colormap; others ``[0, vmax]``. ``vmax=None`` takes the 99th
    percentile of |d| so a few outliers do not wash the map out.
    """
    if type(disp).__module__.startswith("torch"):
        disp = disp.detach().cpu().numpy()
    d = np.asarray(disp, dtype=np.float32)
    d = d.reshape([s for s in d.shape if s != 1]) if d.ndim > 2 else d
    if d.ndim != 2:
        raise RsadaptError(f"save_disparity_png({path}): expected an H×W disparity, got shape {np.shape(disp)}")
    finite = d[np.isfinite(d)]
    if signed is None:
        signed = bool(finite.size and finite.min() < 0)
    if vmax is None:
        vmax = float(np.percentile(np.abs(finite), 99)) if finite.size else 1.0
    if not np.isfinite(vmax) or vmax <= 0:
        vmax = 1.0
    vmin = -vmax if signed else 0.0
    cmap = SIGNED_CMAP if signed else UNSIGNED_CMAP
    rgb = colorize(d, vmin=vmin, vmax=vmax, cmap=cmap, nodata_color=nodata_color)
    if colorbar:
        rgb = np.concatenate([rgb, _colour_bar(d.shape[0], vmin=vmin, vmax=vmax, cmap=cmap, signed=signed)], axis=1)
    write_png(path, rgb)
    return rgb
