"""Label-free scores of a stereo model on a target (no ground truth read), and their combination.

- ``ce``: the left-right consistency error of :func:`rsadapt.losses.consistency_error` (px; the study's
  criterion). A model that predicts one constant everywhere is perfectly consistent (CE = 0): CE alone
  cannot rank it, which is why the photometric score is there;
- ``census``: the mean census Hamming distance (share of the 48 bits that differ) between the left image
  and the right image warped under the prediction (:func:`rsadapt.classic.vertical_offset` at dy = 0):
  ~0.5 for unrelated images, lower the better the warp explains the left view;
- ``bounds``: the share of predicted pixels within ``margin`` px of the model's range ends: a range too
  narrow for the target saturates there.

:func:`combine` ranks by CE (the criterion that tracks EPE) with the other two as guards against what CE
cannot see: the CE minus the best one over the models compared, divided by the larger of its spread and
:data:`CE_FLOOR` (differences too small to matter are not stretched to the full scale), plus one unit per
:data:`CENSUS_STEP` of census residual beyond :data:`CENSUS_TOLERANCE` above the best model's (a warp that
explains the left image clearly worse: a constant or a smeared prediction), plus one unit per
:data:`BOUNDS_STEP` of predictions at the range ends beyond :data:`BOUNDS_TOLERANCE`. Lower is better;
0 is the most consistent model with no guard raised.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import RsadaptError

SCORE_KEYS = ("ce", "census", "bounds")
CE_FLOOR = 0.5            # px
CENSUS_TOLERANCE = 0.05   # share of census bits (0.05 ≈ 2.4 of 48)
CENSUS_STEP = 0.02
BOUNDS_TOLERANCE = 0.02   # share of pixels
BOUNDS_STEP = 0.02


def center_crop(t: torch.Tensor, size: int | None) -> torch.Tensor:
    if not size:
        return t
    h, w = t.shape[-2:]
    ch, cw = min(h, size), min(w, size)
    top, left = (h - ch) // 2, (w - cw) // 2
    return t[..., top:top + ch, left:left + cw]


@torch.inference_mode()
def pair_scores(model, left: torch.Tensor, right: torch.Tensor, bit_depth: int, *, margin: float = 1.0,
                d_left: torch.Tensor | None = None, d_right: torch.Tensor | None = None) -> dict[str, float]:
    """Scores of one C×H×W raw pair. ``d_left`` / ``d_right`` (1×1×H×W) replace the model's predictions
    (``model`` then only gives the range)."""
    from ..classic import vertical_offset
    from ..losses import consistency_error
    from ..losses.consistency import image_data_mask

    lb, rb = left[None].float(), right[None].float()
    if d_left is None:
        d_left = model(lb, rb).disparity
    if d_right is None:
        d_right = model.predict_right(lb, rb).disparity
    d_left, d_right = d_left.float(), d_right.float()
    data_l, data_r = image_data_mask(lb), image_data_mask(rb)
    ce = float(consistency_error(d_left, d_right, (data_l, data_r)))
    dl = d_left[0, 0].numpy()
    _, costs = vertical_offset(left.numpy().transpose(1, 2, 0), right.numpy().transpose(1, 2, 0),
                               np.where(data_l[0, 0].numpy(), dl, np.nan), offsets=[0.0], bit_depth=bit_depth)
    census = costs[0.0]
    dmin, dmax = (float(v) for v in model.disp_range)
    pred = dl[data_l[0, 0].numpy() & np.isfinite(dl)]
    bounds = float(((pred <= dmin + margin) | (pred >= dmax - 1 - margin)).mean()) if pred.size else 1.0
    return {"ce": ce, "census": float(census), "bounds": bounds}


def target_pairs(dataset, *, max_pairs: int = 8, crop: int | None = 512) -> list[tuple]:
    """``(left, right, bit depth)`` of the first ``max_pairs`` pairs (centre crops of ``crop`` px; 0 / None:
    whole), read once and scored by every model (:func:`model_scores` ``pairs=``)."""
    n = min(len(dataset), int(max_pairs))
    if n == 0:
        raise RsadaptError(f"{getattr(dataset, 'spec', 'dataset')}: the dataset holds no pair")
    out = []
    for i in range(n):
        sample = dataset[i]
        bits = int(sample.get("meta", {}).get("bit_depth", 8) or 8)
        out.append((center_crop(sample["left"], crop), center_crop(sample["right"], crop), bits))
    return out


def model_scores(model, dataset, *, max_pairs: int = 8, crop: int | None = 512, margin: float = 1.0,
                 progress=None, pairs: list[tuple] | None = None) -> dict[str, float]:
    """Image-mean scores over the first ``max_pairs`` pairs (centre crops of ``crop`` px; 0 / None: whole),
    or over ``pairs`` already read by :func:`target_pairs`."""
    pairs = target_pairs(dataset, max_pairs=max_pairs, crop=crop) if pairs is None else pairs
    model.eval()
    rows = []
    for i, (left, right, bits) in enumerate(pairs):
        if left.shape[0] != model.in_chans:
            raise RsadaptError(f"{getattr(dataset, 'spec', 'dataset')}: {left.shape[0]} band(s), but the model "
                               f"{model.card.name} reads {model.in_chans} (select bands with ?bands=...)")
        rows.append(pair_scores(model, left, right, bits, margin=margin))
        if progress:
            progress(i + 1, len(pairs))
    return {k: float(np.mean([r[k] for r in rows])) for k in SCORE_KEYS} | {"n_pairs": len(pairs)}


def combine(scores: dict[str, dict[str, float]]) -> dict[str, float]:
    """``{name: combined score}`` (0 = best) from ``{name: {ce, census, bounds}}``; a model missing a score
    gets the worst value of it."""
    finite = {k: [s[k] for s in scores.values() if math.isfinite(s.get(k, math.nan))] for k in SCORE_KEYS}
    out = {}
    for name, s in scores.items():
        ce = s.get("ce", math.nan)
        ce_vals = finite["ce"]
        if ce_vals:
            best, spread = min(ce_vals), max(ce_vals) - min(ce_vals)
            ce = ce if math.isfinite(ce) else max(ce_vals)
            total = (ce - best) / max(spread, CE_FLOOR)
        else:
            total = 0.0
        census = s.get("census", math.nan)
        if finite["census"]:
            census = census if math.isfinite(census) else 1.0
            total += max(0.0, census - min(finite["census"]) - CENSUS_TOLERANCE) / CENSUS_STEP
        bounds = s.get("bounds", math.nan)
        bounds = bounds if math.isfinite(bounds) else 1.0
        total += max(0.0, bounds - BOUNDS_TOLERANCE) / BOUNDS_STEP
        out[name] = total
    return out
