"""A dataset's domain profile (descriptors of up to ``max_pairs`` pairs, a few crops each) and the domain
distance between two profiles.

The distance of one group is the root mean square, over its features, of the difference of the two means
in units of the pooled within-domain standard deviation: "how many typical crop-to-crop variations apart"
the domains are. The part a finite sample explains (1/n_a + 1/n_b in those units) is subtracted, so two
samples of one domain are ≈ 0 apart whatever their size, and each squared term is clipped at
:data:`Z_CLIP`² so that one degenerate feature (constant in both domains) cannot decide alone.
The domain distance is the weighted mean of the group distances.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import RsadaptError
from .descriptors import DEFAULT_SEARCH_RANGE, IMAGE_GROUPS, crop_descriptors

GROUPS = IMAGE_GROUPS + ("encoder",)
Z_CLIP = 5.0
DEFAULT_MAX_PAIRS = 8
DEFAULT_CROP = 256


@dataclass
class DomainProfile:
    spec: str
    groups: dict[str, np.ndarray]  # group → n_crops × n_features
    n_pairs: int
    bands: int
    bit_depth: int
    encoder: str | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_crops(self) -> int:
        return int(next(iter(self.groups.values())).shape[0])

    def to_dict(self) -> dict:
        return {"spec": self.spec, "n_pairs": self.n_pairs, "n_crops": self.n_crops, "bands": self.bands,
                "bit_depth": self.bit_depth, "encoder": self.encoder,
                "mean": {g: v.mean(axis=0).tolist() for g, v in self.groups.items()}}


def crop_windows(h: int, w: int, size: int, per_pair: int) -> list[tuple[int, int, int, int]]:
    """Up to ``per_pair`` non-overlapping size×size windows on a centred grid (the whole image when
    smaller): (top, left, height, width)."""
    ch, cw = min(h, size), min(w, size)
    ny, nx = max(1, h // ch), max(1, w // cw)
    cells = [(y, x) for y in range(ny) for x in range(nx)]
    if len(cells) > per_pair:  # spread the kept ones over the grid
        cells = [cells[i] for i in np.linspace(0, len(cells) - 1, per_pair).round().astype(int)]
    oy, ox = (h - ny * ch) // 2, (w - nx * cw) // 2
    return [(oy + y * ch, ox + x * cw, ch, cw) for y, x in cells]


def _bit_depth(sample, left: np.ndarray) -> int:
    bits = sample.get("meta", {}).get("bit_depth") if isinstance(sample, dict) else None
    if bits:
        return int(bits)
    from ..adapter.stats import infer_bit_depth

    return infer_bit_depth(float(np.nanmax(left)) if np.isfinite(left).any() else 255.0)


def profile_dataset(dataset, *, spec: str = "", max_pairs: int = DEFAULT_MAX_PAIRS, crop: int = DEFAULT_CROP,
                    crops_per_pair: int = 4, encoder=None, search_range=DEFAULT_SEARCH_RANGE,
                    progress=None) -> DomainProfile:
    """Descriptors of the first ``max_pairs`` pairs of ``dataset`` (a spec or a StereoDataset); never reads
    ground truth."""
    from ..api import load_dataset

    if isinstance(dataset, str):
        spec = spec or dataset
        dataset = load_dataset(dataset, gt=False)
    spec = spec or str(getattr(dataset, "spec", "dataset"))
    n = min(len(dataset), int(max_pairs))
    if n == 0:
        raise RsadaptError(f"{spec}: the dataset holds no pair")
    rows: dict[str, list[np.ndarray]] = {g: [] for g in GROUPS if g != "encoder" or encoder is not None}
    bands = bits = 0
    for i in range(n):
        sample = dataset[i]
        left = sample["left"].numpy().transpose(1, 2, 0)
        right = sample["right"].numpy().transpose(1, 2, 0)
        bits = _bit_depth(sample, left)
        bands = left.shape[2]
        for top, lft, h, w in crop_windows(left.shape[0], left.shape[1], crop, crops_per_pair):
            lc, rc = left[top:top + h, lft:lft + w], right[top:top + h, lft:lft + w]
            for g, v in crop_descriptors(lc, rc, bits, search_range=search_range).items():
                rows[g].append(v)
            if encoder is not None:
                rows["encoder"].append(encoder.encode(lc, bits))
        if progress:
            progress(i + 1, n)
    groups = {g: np.stack(v) for g, v in rows.items()}
    return DomainProfile(spec, groups, n, bands, bits, encoder.name if encoder is not None else None)


def group_distance(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt(mean over features of max(0, (mean_a − mean_b)² / pooled variance − 1/n_a − 1/n_b)), each term
    clipped at Z_CLIP²."""
    if a.shape[1] != b.shape[1]:
        raise RsadaptError(f"profiles of different layouts ({a.shape[1]} vs {b.shape[1]} features)")
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    var = 0.5 * (a.var(axis=0) + b.var(axis=0))
    # a feature nearly constant within both domains: measure it against 5 % of its magnitude instead
    floor = (0.05 * np.maximum(np.abs(mu_a), np.abs(mu_b))) ** 2 + 1e-12
    z2 = (mu_a - mu_b) ** 2 / np.maximum(var, floor) - (1.0 / len(a) + 1.0 / len(b))
    return float(np.sqrt(np.clip(z2, 0.0, Z_CLIP ** 2).mean()))


def domain_distance(target: DomainProfile, candidate: DomainProfile,
                    weights: dict[str, float] | None = None) -> dict[str, float]:
    """``{group: distance, ..., "total": weighted mean}`` over the groups both profiles have."""
    shared = [g for g in GROUPS if g in target.groups and g in candidate.groups]
    out = {g: group_distance(target.groups[g], candidate.groups[g]) for g in shared}
    w = {g: float((weights or {}).get(g, 1.0)) for g in shared}
    norm = sum(w.values())
    if norm <= 0:
        raise RsadaptError(f"domain distance: the group weights {weights} leave no group")
    out["total"] = sum(w[g] * out[g] for g in shared) / norm
    return out
