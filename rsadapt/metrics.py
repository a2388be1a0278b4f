"""Signed disparity metrics over an explicit valid mask.

Every metric is computed from a few additive sums (pixel counts, error sums, bad-pixel counts), so a
dataset's pixel-weighted figure is the finalised sum of its images' sums — never an average of ratios.

Definitions (``err = |pred − gt|``, over the valid ground-truth pixels):

- ``epe``: mean ``err``; ``rmse``: ``sqrt(mean(err²))`` — both over pixels whose prediction is finite.
- ``d1``: fraction with ``err > 3`` **and** ``err > 0.05·|gt|`` (KITTI 2015 definition).
- ``d1_abs3``: fraction with ``err > 3`` (as WHU-Stereo / HMSMNet report "D1").
- ``bad0.5``, ``bad1``, ``bad2``, ``bad3``: fraction with ``err > t``.
- ``n_pixels``: number of valid ground-truth pixels evaluated.
- ``pred_valid_frac``: fraction of those pixels whose prediction is finite.

A non-finite prediction (NaN, ±inf: "no answer") is an error of +inf: it is bad in every threshold and in
both D1 variants, but it is left out of ``epe``/``rmse`` (one would make them infinite) —
``pred_valid_frac`` says how many were left out. Fractions are in [0, 1]; :func:`format_metrics` prints
them as percentages. An empty valid mask gives NaN metrics with ``n_pixels == 0`` (never an error).
Negative disparities are ordinary values: nothing here assumes ``gt > 0``.
"""
from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from .errors import RsadaptError

BAD_THRESHOLDS = (0.5, 1.0, 2.0, 3.0)
BAD_KEYS = tuple(f"bad{t:g}" for t in BAD_THRESHOLDS)  # bad0.5, bad1, bad2, bad3
METRIC_KEYS = ("epe", "d1", "d1_abs3", *BAD_KEYS, "rmse", "n_pixels", "pred_valid_frac")
RATIO_KEYS = tuple(k for k in METRIC_KEYS if k != "n_pixels")
FRACTION_KEYS = ("d1", "d1_abs3", *BAD_KEYS, "pred_valid_frac")

# Additive sums every metric is derived from.
SUM_KEYS = ("n", "n_pred_finite", "sum_err", "sum_sq_err", "n_d1", "n_d1_abs3", *(f"n_{k}" for k in BAD_KEYS))


def _as_numpy(x: Any, what: str) -> np.ndarray:
    if x is None:
        raise RsadaptError(f"{what} is None")
    if type(x).__module__.startswith("torch"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _squeezed_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(s for s in shape if s != 1)


def _match(a: np.ndarray, b: np.ndarray, what_a: str, what_b: str) -> np.ndarray:
    """``a`` reshaped to ``b``'s shape; shapes may differ only by size-1 axes (B×1×H×W vs B×H×W)."""
    if a.shape == b.shape:
        return a
    if _squeezed_shape(a.shape) != _squeezed_shape(b.shape):
        raise RsadaptError(f"shape mismatch: {what_a} is {tuple(a.shape)}, {what_b} is {tuple(b.shape)}")
    return a.reshape(b.shape)


def _check_range(disp_range) -> tuple[float, float] | None:
    if disp_range is None:
        return None
    try:
        dmin, dmax = (float(v) for v in disp_range)
    except (TypeError, ValueError):
        raise RsadaptError(f"disp_range must be (dmin, dmax), got {disp_range!r}") from None
    if not dmin < dmax:
        raise RsadaptError(f"disp_range must satisfy dmin < dmax, got {disp_range!r}")
    return dmin, dmax


def valid_mask(gt, *, nodata: float | None = None, disp_range=None, valid=None) -> np.ndarray:
    """Boolean mask of ground-truth pixels to evaluate: finite, not ``nodata``, inside ``[dmin, dmax)``
    when ``disp_range`` is given, and inside ``valid`` when given. ``nodata`` may be a number, ±inf, NaN
    or None (NaN/±inf are always invalid, so those values need no flag). 0 is a valid disparity."""
    gt = _as_numpy(gt, "gt")
    mask = np.isfinite(gt)
    if nodata is not None:
        nodata = float(nodata)
        if math.isfinite(nodata):
            mask &= gt != nodata
    rng = _check_range(disp_range)
    if rng is not None:
        with np.errstate(invalid="ignore"):
            mask &= (gt >= rng[0]) & (gt < rng[1])
    if valid is not None:
        v = _match(_as_numpy(valid, "valid"), gt, "valid", "gt")
        mask &= v.astype(bool)
    return mask


def metric_sums(pred, gt, *, nodata=None, valid=None, disp_range=None) -> dict[str, float]:
    """The additive sums of one prediction (see the module docstring); :func:`finalize` turns them into metrics."""
    gt = _as_numpy(gt, "gt")
    pred = _match(_as_numpy(pred, "pred"), gt, "pred", "gt")
    mask = valid_mask(gt, nodata=nodata, disp_range=disp_range, valid=valid)
    g = gt[mask].astype(np.float64)
    p = pred[mask].astype(np.float64)
    finite = np.isfinite(p)
    err = np.where(finite, np.abs(p - g), np.inf)  # no answer = infinitely wrong
    err_finite = err[finite]
    sums = {
        "n": float(g.size),
        "n_pred_finite": float(np.count_nonzero(finite)),
        "sum_err": float(err_finite.sum()),
        "sum_sq_err": float(np.square(err_finite).sum()),
        "n_d1": float(np.count_nonzero((err > 3.0) & (err > 0.05 * np.abs(g)))),
        "n_d1_abs3": float(np.count_nonzero(err > 3.0)),
    }
    for key, t in zip(BAD_KEYS, BAD_THRESHOLDS):
        sums[f"n_{key}"] = float(np.count_nonzero(err > t))
    return sums


def finalize(sums: dict[str, float]) -> dict[str, float]:
    """Metrics from (possibly summed) :func:`metric_sums`; NaN everywhere when nothing was evaluated."""
    n, n_fin = sums["n"], sums["n_pred_finite"]
    nan = float("nan")
    out: dict[str, float] = {
        "epe": sums["sum_err"] / n_fin if n_fin else nan,
        "d1": sums["n_d1"] / n if n else nan,
        "d1_abs3": sums["n_d1_abs3"] / n if n else nan,
    }
    for key in BAD_KEYS:
        out[key] = sums[f"n_{key}"] / n if n else nan
    out["rmse"] = math.sqrt(sums["sum_sq_err"] / n_fin) if n_fin else nan
    out["n_pixels"] = int(n)
    out["pred_valid_frac"] = n_fin / n if n else nan
    return out


def compute_metrics(pred, gt, *, nodata=None, valid=None, disp_range=None) -> dict[str, float]:
    """Metrics of one prediction against ground truth (numpy or torch, any matching shape).

    Returns a dict with the keys of :data:`METRIC_KEYS`; fractions are in [0, 1].
    """
    return finalize(metric_sums(pred, gt, nodata=nodata, valid=valid, disp_range=disp_range))


class MetricAccumulator:
    """Aggregate metrics over a dataset, both pixel-weighted and as a mean of per-image values.

    ``nodata`` and ``disp_range`` given here are the defaults of every :meth:`update`.
    """

    def __init__(self, *, nodata=None, disp_range=None):
        self.nodata = nodata
        self.disp_range = _check_range(disp_range)
        self._totals = dict.fromkeys(SUM_KEYS, 0.0)
        self._per_image: list[dict[str, Any]] = []

    def __len__(self) -> int:
        return len(self._per_image)

    def update(self, pred, gt, *, image_id=None, nodata=..., valid=None, disp_range=...) -> dict[str, float]:
        """Add one image; returns its metrics. ``...`` means: use the accumulator's default."""
        sums = metric_sums(pred, gt, nodata=self.nodata if nodata is ... else nodata, valid=valid,
                           disp_range=self.disp_range if disp_range is ... else disp_range)
        for key in SUM_KEYS:
            self._totals[key] += sums[key]
        metrics = finalize(sums)
        image_id = str(len(self._per_image)) if image_id is None else image_id
        self._per_image.append({"id": image_id, **metrics})
        return metrics

    def update_batch(self, pred, gt, *, image_ids: Iterable | None = None, nodata=..., valid=None,
                     disp_range=...) -> list[dict[str, float]]:
        """Add each item along the first axis (B×1×H×W or B×H×W) as its own image."""
        gt_np = _as_numpy(gt, "gt")
        pred_np = _as_numpy(pred, "pred")
        if pred_np.shape[:1] != gt_np.shape[:1]:
            raise RsadaptError(f"batch size mismatch: pred is {pred_np.shape}, gt is {gt_np.shape}")
        valid_np = None if valid is None else _as_numpy(valid, "valid")
        ids = [None] * gt_np.shape[0] if image_ids is None else list(image_ids)
        if len(ids) != gt_np.shape[0]:
            raise RsadaptError(f"image_ids has {len(ids)} entries for a batch of {gt_np.shape[0]}")
        return [self.update(pred_np[i], gt_np[i], image_id=ids[i], nodata=nodata,
                            valid=None if valid_np is None else valid_np[i], disp_range=disp_range)
                for i in range(gt_np.shape[0])]

    def merge(self, other: "MetricAccumulator") -> "MetricAccumulator":
        """Add another accumulator's images (e.g. from another worker)."""
        for key in SUM_KEYS:
            self._totals[key] += other._totals[key]
        self._per_image.extend(dict(r) for r in other._per_image)
        return self

    def result(self) -> dict[str, Any]:
        """``pixel`` (from summed counts), ``image_mean`` (mean over images with ≥ 1 valid pixel, of each
        metric that is finite for the image), ``per_image``, ``n_images``, ``n_images_evaluated``, ``n_pixels``."""
        evaluated = [r for r in self._per_image if r["n_pixels"] > 0]
        image_mean = {}
        for key in RATIO_KEYS:
            vals = [r[key] for r in evaluated if math.isfinite(r[key])]
            image_mean[key] = float(np.mean(vals)) if vals else float("nan")
        return {
            "pixel": finalize(self._totals),
            "image_mean": image_mean,
            "per_image": [dict(r) for r in self._per_image],
            "n_images": len(self._per_image),
            "n_images_evaluated": len(evaluated),
            "n_pixels": int(self._totals["n"]),
        }


def format_metrics(metrics: dict[str, Any], *, width: int = 16) -> str:
    """One line per metric: fractions as percentages, pixel errors with 3 decimals."""
    lines = []
    for key in METRIC_KEYS:
        if key not in metrics:
            continue
        value = metrics[key]
        if key == "n_pixels":
            text = f"{int(value)}"
        elif value is None or not math.isfinite(value):
            text = "nan"
        elif key in FRACTION_KEYS:
            text = f"{100.0 * value:.2f}%"
        else:
            text = f"{value:.3f}"
        lines.append(f"{key:<{width}}{text}")
    return "\n".join(lines)


__all__ = ["valid_mask", "compute_metrics", "metric_sums", "finalize", "MetricAccumulator", "format_metrics",
           "METRIC_KEYS", "BAD_THRESHOLDS"]
