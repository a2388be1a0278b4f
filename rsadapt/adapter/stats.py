"""Per-band statistics of a dataset's raw band values, for ``normalization="dataset"``.

Streaming and exact: each image contributes (count, mean, M2) per band computed in float64, merged
with Chan et al.'s pairwise update, so a thousand 16-bit tiles never lose precision or memory.
Pixels excluded: non-finite values, the image nodata value when one is declared, and black borders
(pixels that are exactly 0 in *every* band, what rectification leaves outside the footprint).
Both views of every pair are counted: the network sees both with the same numbers.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from ..errors import RsadaptError

# Bit depths a sensor actually delivers; the smallest one holding the maximum is recorded.
_KNOWN_BIT_DEPTHS = (8, 10, 11, 12, 14, 16)


@dataclass
class Stats:
    """Band statistics: ``mean[b]``, ``std[b]`` over ``count[b]`` valid pixels."""

    bands: int
    mean: list[float]
    std: list[float]
    count: list[int]
    minimum: list[float] = field(default_factory=list)
    maximum: list[float] = field(default_factory=list)
    bit_depth: int | None = None
    nodata: float | None = None
    n_images: int = 0
    source: str = ""

    def __post_init__(self) -> None:
        for key in ("mean", "std", "count"):
            if len(getattr(self, key)) != self.bands:
                raise RsadaptError(f"stats: {key} has {len(getattr(self, key))} values for {self.bands} bands")
        if any(not (s > 0 and math.isfinite(s)) for s in self.std):
            raise RsadaptError(f"stats: std must be positive and finite, got {self.std}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        from ..utils import atomic_write_text

        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "stats") -> "Stats":
        if not isinstance(data, dict):
            raise RsadaptError(f"{where}: expected a JSON object")
        allowed = set(cls.__dataclass_fields__)
        unknown = [k for k in data if k not in allowed]
        if unknown:
            raise RsadaptError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")
        for key in ("bands", "mean", "std", "count"):
            if key not in data:
                raise RsadaptError(f"{where}: missing key {key!r}")
        try:
            return cls(**data)
        except RsadaptError as exc:
            raise RsadaptError(f"{where}: {str(exc).removeprefix('stats: ')}") from None

    @classmethod
    def load(cls, path: str | Path) -> "Stats":
        from ..jsonfile import read_json

        return cls.from_dict(read_json(path, "stats"), where=str(path))

    @classmethod
    def coerce(cls, value: "Stats | str | Path | dict | None") -> "Stats | None":
        if value is None or isinstance(value, Stats):
            return value
        if isinstance(value, dict):
            return cls.from_dict(value)
        if isinstance(value, (str, Path)):
            return cls.load(value)
        raise RsadaptError(f"stats must be a Stats, a dict or a path to stats.json, got {type(value).__name__}")


class _BandAccumulator:
    """Chan's parallel (count, mean, M2) merge per band, in float64."""

    def __init__(self, bands: int) -> None:
        self.bands = bands
        self.count = np.zeros(bands, dtype=np.float64)
        self.mean = np.zeros(bands, dtype=np.float64)
        self.m2 = np.zeros(bands, dtype=np.float64)
        self.minimum = np.full(bands, np.inf)
        self.maximum = np.full(bands, -np.inf)

    def add(self, values: np.ndarray) -> None:
        """``values``: N×bands float64 valid pixels of one image."""
        n_b = float(values.shape[0])
        if n_b == 0:
            return
        mean_b = values.mean(axis=0)
        m2_b = ((values - mean_b) ** 2).sum(axis=0)
        n_a = self.count
        total = n_a + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (n_b / total)
        self.m2 = self.m2 + m2_b + delta ** 2 * (n_a * n_b / total)
        self.count = total
        self.minimum = np.minimum(self.minimum, values.min(axis=0))
        self.maximum = np.maximum(self.maximum, values.max(axis=0))


def valid_pixel_mask(image: np.ndarray, nodata: float | None = None) -> np.ndarray:
    """H×W bool for a C×H×W image: finite in every band, not nodata, not a black-border pixel."""
    mask = np.isfinite(image).all(axis=0)
    if nodata is not None and math.isfinite(nodata):
        mask &= ~(image == nodata).any(axis=0)
    mask &= (image != 0).any(axis=0)
    return mask


def infer_bit_depth(maximum: float) -> int:
    for bits in _KNOWN_BIT_DEPTHS:
        if maximum < 2 ** bits:
            return bits
    return 32


def compute_stats(dataset: Iterable[dict], *, nodata: float | None = None, max_samples: int | None = None,
                  progress: bool = True, source: str = "") -> Stats:
    """Band statistics of every valid pixel of both views of ``dataset`` (samples per docs/internals.md).

    ``nodata`` is the *image* nodata value (not the disparity one); ``bit_depth`` is taken from the
    samples' ``meta["bit_depth"]`` when they carry it, else inferred from the maximum value.
    """
    from tqdm.auto import tqdm

    total = len(dataset) if hasattr(dataset, "__len__") else None
    if max_samples is not None:
        total = min(total, max_samples) if total is not None else max_samples
    acc: _BandAccumulator | None = None
    bit_depths: set[int] = set()
    n_images = 0
    bar = tqdm(total=total, desc="stats", unit="pair", disable=not progress)
    try:
        for index, sample in enumerate(dataset):
            if max_samples is not None and index >= max_samples:
                break
            meta = sample.get("meta", {}) if isinstance(sample, dict) else {}
            if meta.get("bit_depth"):
                bit_depths.add(int(meta["bit_depth"]))
            for view in ("left", "right"):
                if view not in sample:
                    raise RsadaptError(f"stats: sample {index} has no {view!r} image")
                image = sample[view]
                image = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
                if image.ndim == 2:
                    image = image[None]
                image = image.astype(np.float64, copy=False)
                if acc is None:
                    acc = _BandAccumulator(image.shape[0])
                elif image.shape[0] != acc.bands:
                    raise RsadaptError(f"stats: sample {index} ({meta.get('id', '?')}) {view} has "
                                       f"{image.shape[0]} bands, earlier samples {acc.bands}")
                mask = valid_pixel_mask(image, nodata)
                acc.add(image[:, mask].T)
                n_images += 1
            bar.update(1)
    finally:
        bar.close()
    if acc is None or not (acc.count > 0).all():
        raise RsadaptError(f"stats: no valid pixel in {source or 'the dataset'} (all nodata or black)")
    std = np.sqrt(acc.m2 / acc.count)
    std = np.where(std > 0, std, 1.0)  # a constant band: leave its scale alone rather than divide by 0
    if len(bit_depths) > 1:
        raise RsadaptError(f"stats: samples of {source or 'the dataset'} mix bit depths {sorted(bit_depths)}")
    bit_depth = bit_depths.pop() if bit_depths else infer_bit_depth(float(acc.maximum.max()))
    return Stats(bands=acc.bands, mean=acc.mean.tolist(), std=std.tolist(), count=[int(c) for c in acc.count],
                 minimum=acc.minimum.tolist(), maximum=acc.maximum.tolist(), bit_depth=bit_depth,
                 nodata=nodata, n_images=n_images, source=source)
