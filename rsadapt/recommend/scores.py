"""Label-free scores of a stereo model on a target (no ground truth read), and their combination.

- ``ce``: the left-right consistency error of :func:`rsadapt.losses.consistency_error` (px; the study's
  criterion). A model that predicts one constant everywhere is perfectly consistent (CE = 0): CE alone
  cannot rank it, which is why the photometric score is there;
- ``census``: the mean census Hamming distance (share of the 48 bits that differ) between the left image
  and the right image warped under the prediction (:func:`rsadapt.classic.vertical_offset` at dy = 0):
  ~0.5 for unrelated images, lower the better the warp explains the left view;
- ``bounds``: the share of predicted pixels within ``margin`` px of the model's range ends: a range too
  narrow for the target saturates there.

:func:`combine` puts them on one scale over the models compared: each score minus the best one, divided
by the larger of its spread and a floor (:data:`SCORE_FLOORS`, so that differences too small to matter
are not stretched to the full scale), averaged with :data:`SCORE_WEIGHTS`. Lower is better.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import RsadaptError

SCORE_KEYS = ("ce", "census", "bounds")
SCORE_WEIGHTS = {"ce": 1.0, "census": 1.0, "bounds": 1.0}
SCORE_FLOORS = {"ce": 0.5, "census": 0.02, "bounds": 0.02}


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


def model_scores(model, dataset, *, max_pairs: int = 8, crop: int | None = 512, margin: float = 1.0,
                 progress=None) -> dict[str, float]:
    """Image-mean scores over the first ``max_pairs`` pairs (centre crops of ``crop`` px; 0 / None: whole)."""
    n = min(len(dataset), int(max_pairs))
    if n == 0:
        raise RsadaptError(f"{getattr(dataset, 'spec', 'dataset')}: the dataset holds no pair")
    model.eval()
    rows = []
    for i in range(n):
        sample = dataset[i]
        bits = int(sample.get("meta", {}).get("bit_depth", 8) or 8)
        left, right = center_crop(sample["left"], crop), center_crop(sample["right"], crop)
        if left.shape[0] != model.in_chans:
            raise RsadaptError(f"{getattr(dataset, 'spec', 'dataset')}: {left.shape[0]} band(s), but the model "
                               f"{model.card.name} reads {model.in_chans} (select bands with ?bands=...)")
        rows.append(pair_scores(model, left, right, bits, margin=margin))
        if progress:
            progress(i + 1, n)
    return {k: float(np.mean([r[k] for r in rows])) for k in SCORE_KEYS} | {"n_pairs": n}


def combine(scores: dict[str, dict[str, float]], weights: dict[str, float] | None = None) -> dict[str, float]:
    """``{name: combined score}`` (0 = best on every score) from ``{name: {ce, census, bounds}}``."""
    weights = {**SCORE_WEIGHTS, **(weights or {})}
    out = {name: 0.0 for name in scores}
    total = sum(weights[k] for k in SCORE_KEYS)
    for key in SCORE_KEYS:
        values = {n: s[key] for n, s in scores.items() if math.isfinite(s.get(key, math.nan))}
        if not values:
            continue
        best, spread = min(values.values()), max(values.values()) - min(values.values())
        scale = max(spread, SCORE_FLOORS[key])
        for name in scores:
            v = values.get(name)
            out[name] += weights[key] * ((v - best) / scale if v is not None else 1.0) / total
    return out
