"""Rank agreement between a predicted order and a measured one: Spearman's rho and pairwise agreement."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def ranks(values: Sequence[float]) -> np.ndarray:
    """1-based ranks, ties sharing their average rank."""
    v = np.asarray(values, np.float64)
    order = np.argsort(v, kind="mergesort")
    out = np.empty(len(v), np.float64)
    i = 0
    while i < len(v):
        j = i
        while j + 1 < len(v) and v[order[j + 1]] == v[order[i]]:
            j += 1
        out[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return out


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rho (Pearson correlation of the tie-averaged ranks); NaN under 2 points or a constant."""
    keep = [(a, b) for a, b in zip(x, y) if math.isfinite(a) and math.isfinite(b)]
    if len(keep) < 2:
        return float("nan")
    rx, ry = ranks([a for a, _ in keep]), ranks([b for _, b in keep])
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float((rx ** 2).sum() * (ry ** 2).sum()))
    return float((rx * ry).sum() / den) if den > 0 else float("nan")


def pairwise_agreement(x: Sequence[float], y: Sequence[float]) -> float:
    """Share of pairs that x and y order the same way (a tie in either counts one half)."""
    keep = [(a, b) for a, b in zip(x, y) if math.isfinite(a) and math.isfinite(b)]
    total, agree = 0, 0.0
    for i in range(len(keep)):
        for j in range(i + 1, len(keep)):
            dx, dy = keep[i][0] - keep[j][0], keep[i][1] - keep[j][1]
            total += 1
            agree += 0.5 if dx == 0 or dy == 0 else float((dx > 0) == (dy > 0))
    return agree / total if total else float("nan")
