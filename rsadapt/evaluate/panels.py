"""PNG panels of one prediction: left | ground truth | prediction | signed error.

Disparities and errors are signed, so both colour scales are diverging and symmetric about 0: ground
truth and prediction share ``±max(|p2|, |p98|)`` of the valid ground truth and the prediction, the
error panel uses ``±p98(|error|)``. Invalid pixels are grey. A colour bar with its bound is drawn
under each coloured panel.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DISPARITY_CMAP = "RdBu_r"
ERROR_CMAP = "PuOr_r"
_INVALID_RGB = (128, 128, 128)
_MAX_PANEL_WIDTH = 768


def _stretch(image_chw: np.ndarray) -> np.ndarray:
    """Raw bands (any bit depth) → H×W×3 uint8 with a 2–98 % stretch over the pixels holding data."""
    img = np.asarray(image_chw, dtype=np.float64)
    img = img[:3] if img.shape[0] >= 3 else np.repeat(img[:1], 3, axis=0)
    img = img.transpose(1, 2, 0)
    has_data = np.any(img != 0, axis=-1)
    vals = img[has_data] if has_data.any() else img.reshape(-1, 3)
    lo, hi = np.percentile(vals, 2), np.percentile(vals, 98)
    out = np.clip((img - lo) / max(hi - lo, 1e-9), 0, 1) * 255
    return out.astype(np.uint8)


def symmetric_bound(*arrays: np.ndarray, q: float = 98.0) -> float:
    """``max(|p(100−q)|, |p(q)|)`` over the finite values of the arrays (≥ a tiny positive number)."""
    vals = np.concatenate([a[np.isfinite(a)].ravel() for a in arrays]) if arrays else np.zeros(0)
    if vals.size == 0:
        return 1.0
    return float(max(abs(np.percentile(vals, 100 - q)), abs(np.percentile(vals, q)), 1e-6))


def colorize_signed(values: np.ndarray, bound: float, cmap: str) -> np.ndarray:
    """H×W → H×W×3 uint8 on a diverging map with −bound … +bound (0 at the centre); NaN is grey."""
    from matplotlib import colormaps

    t = np.clip((np.nan_to_num(values, nan=0.0) / bound + 1.0) / 2.0, 0.0, 1.0)
    rgb = (colormaps[cmap](t)[..., :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(values)] = _INVALID_RGB
    return rgb


def _colorbar(width: int, bound: float, cmap: str, height: int = 14) -> np.ndarray:
    import cv2

    ramp = np.tile(np.linspace(-bound, bound, width), (height, 1))
    bar = colorize_signed(ramp, bound, cmap)
    label = np.full((16, width, 3), 255, np.uint8)
    cv2.putText(label, f"-{bound:.3g}", (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(label, "0", (width // 2 - 3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(label, f"+{bound:.3g}", (max(width - 48, 0), 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                cv2.LINE_AA)
    return np.concatenate([bar, label], axis=0)


def panel_bounds(gt: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    """(disparity bound, error bound) of a panel — see the module docstring."""
    err = pred - gt
    return symmetric_bound(gt, pred), symmetric_bound(np.abs(err[np.isfinite(err)]))


def save_panel(path, left_chw: np.ndarray, gt: np.ndarray, pred: np.ndarray, *, title: str = "") -> Path:
    """Write the four-panel PNG; ``gt`` is NaN where invalid (the error is then grey too)."""
    import cv2

    gt = np.asarray(gt, np.float64)
    pred = np.asarray(pred, np.float64)
    h, w = gt.shape
    disp_bound, err_bound = panel_bounds(gt, pred)
    bar_h = 30
    blank = np.full((bar_h, w, 3), 255, np.uint8)
    panels = [
        np.concatenate([_stretch(left_chw), blank], axis=0),
        np.concatenate([colorize_signed(gt, disp_bound, DISPARITY_CMAP), _colorbar(w, disp_bound, DISPARITY_CMAP)], 0),
        np.concatenate([colorize_signed(pred, disp_bound, DISPARITY_CMAP), _colorbar(w, disp_bound, DISPARITY_CMAP)], 0),
        np.concatenate([colorize_signed(pred - gt, err_bound, ERROR_CMAP), _colorbar(w, err_bound, ERROR_CMAP)], 0),
    ]
    gap = np.full((h + bar_h, 4, 3), 255, np.uint8)
    row = np.concatenate([p for panel in panels for p in (panel, gap)][:-1], axis=1)
    if w > _MAX_PANEL_WIDTH:  # keep panels of large scenes viewable and small on disk
        scale = _MAX_PANEL_WIDTH / w
        row = cv2.resize(row, (int(row.shape[1] * scale), int(row.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    if title:
        head = np.full((20, row.shape[1], 3), 255, np.uint8)
        cv2.putText(head, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        row = np.concatenate([head, row], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
    return path
