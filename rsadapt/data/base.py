"""The dataset every reader returns: a list of file records turned into sample dicts on demand."""
from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..errors import RsadaptError
from .files import read_disparity_array, read_image_data, read_raster

Sample = dict


@dataclass
class PairRecord:
    """One stereo pair on disk. ``encoding`` says how ``disp`` files store values ("float" or "kitti")."""

    id: str
    left: Path
    right: Path
    disp: Path | None = None
    disp_right: Path | None = None
    city: str = "unknown"
    sensor: str = "unknown"
    encoding: str = "float"
    extra: dict = field(default_factory=dict)

    def files(self) -> list[Path]:
        return [p for p in (self.left, self.right, self.disp, self.disp_right) if p is not None]


def bit_depth_of(dtype: np.dtype, declared: int | None = None) -> int:
    if declared:
        return int(declared)
    dtype = np.dtype(dtype)
    if dtype == np.uint8:
        return 8
    if dtype in (np.uint16, np.int16):
        return 16
    return 32


def parse_band_selection(value: str | Sequence[int] | None, where: str) -> list[int] | None:
    if value is None:
        return None
    if isinstance(value, str):
        try:
            out = [int(v) for v in value.split(",") if v.strip() != ""]
        except ValueError:
            raise RsadaptError(f"{where}: bands must be comma-separated band indices, got {value!r}") from None
    else:
        out = [int(v) for v in value]
    if not out or min(out) < 0:
        raise RsadaptError(f"{where}: bands must be non-negative indices, got {value!r}")
    return out


def _to_tensor_chw(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(array.astype(np.float32, copy=False), -1, 0)))


class StereoDataset(torch.utils.data.Dataset):
    """A stereo dataset (``torch.utils.data.Dataset``) of sample dicts; see docs/data.md.

    A sample whose ``valid`` mask is empty (all nodata) is not returned: ``ds[i]`` warns once and
    returns the next index with data (wrapping around), so ``len`` stays stable for samplers; an error
    is raised only when no sample in the dataset has data.
    """

    def __init__(self, records: Sequence[PairRecord], *, kind: str, spec: str, nodata=None,
                 bands: Sequence[int] | None = None, bit_depth: int | None = None, gt: bool = True,
                 transform: Callable | None = None) -> None:
        self.records = list(records)
        self.kind = kind
        self.spec = spec
        self.nodata = nodata
        self.band_selection = list(bands) if bands is not None else None
        self._declared_bit_depth = bit_depth
        self.gt = gt
        self.transform = transform
        self._empty: set[int] = set()
        self._probe: tuple[int, int] | None = None  # (bands, bit depth) of the first sample

    # -- description -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return f"StereoDataset({self.spec!r}, n={len(self)}, kind={self.kind})"

    @property
    def has_disparity(self) -> bool:
        return self.gt and len(self.records) > 0 and all(r.disp is not None for r in self.records)

    def _probe_first(self) -> tuple[int, int]:
        if self._probe is None:
            if not self.records:
                raise RsadaptError(f"{self.spec}: dataset is empty")
            raw = read_raster(self.records[0].left)
            n = len(self.band_selection) if self.band_selection else raw.shape[2]
            self._probe = (n, bit_depth_of(raw.dtype, self._declared_bit_depth))
        return self._probe

    @property
    def bands(self) -> int:
        """Number of image bands a sample has (after band selection)."""
        return self._probe_first()[0]

    @property
    def bit_depth(self) -> int:
        return self._probe_first()[1]

    def domains(self) -> list[tuple[str, str]]:
        """(city, sensor) of every sample, in order: the study's notion of a domain."""
        return [(r.city, r.sensor) for r in self.records]

    def with_transform(self, transform: Callable | None) -> "StereoDataset":
        """A view of this dataset whose samples pass through ``transform`` after the current one."""
        view = copy.copy(self)
        if transform is None:
            view.transform = None
        elif self.transform is None:
            view.transform = transform
        else:
            from .transforms import Compose

            view.transform = Compose([self.transform, transform])
        return view

    def subset(self, indices: Sequence[int]) -> "StereoDataset":
        view = copy.copy(self)
        view.records = [self.records[i] for i in indices]
        view._empty = set()
        return view

    def check_band_count(self, band_counts: Sequence[int] | None, what: str = "the model") -> None:
        """RsadaptError naming the first file when the samples' band count is not in ``band_counts``."""
        if band_counts is None or self.bands in band_counts:
            return
        raise RsadaptError(f"{self.records[0].left}: {self.bands} band(s), but {what} takes "
                           f"{', '.join(map(str, band_counts))}; select bands with ?bands=...")

    # -- loading ---------------------------------------------------------------------------------
    def _load_image(self, path: Path) -> np.ndarray:
        raw = read_image_data(path)  # a declared image nodata becomes the 0 fill value
        if self.band_selection is not None:
            if max(self.band_selection) >= raw.shape[2]:
                raise RsadaptError(f"{path}: has {raw.shape[2]} band(s); cannot select bands {self.band_selection}")
            raw = raw[..., self.band_selection]
        return raw

    def load_raw(self, index: int) -> Sample:
        """Read sample ``index`` from disk and check it, without the empty-sample substitution."""
        rec = self.records[index]
        left, right = self._load_image(rec.left), self._load_image(rec.right)
        if left.shape != right.shape:
            raise RsadaptError(f"{rec.right}: size {right.shape[1]}x{right.shape[0]}x{right.shape[2]} does not match "
                               f"left {rec.left} ({left.shape[1]}x{left.shape[0]}x{left.shape[2]})")
        sample: Sample = {"left": _to_tensor_chw(left), "right": _to_tensor_chw(right)}
        files = [str(rec.left), str(rec.right)]
        if self.gt:
            for key, path in (("disp", rec.disp), ("disp_right", rec.disp_right)):
                if path is None:
                    continue
                disp = read_disparity_array(path, self.nodata, encoding=rec.encoding)
                if disp.shape != left.shape[:2]:
                    raise RsadaptError(f"{path}: disparity size {disp.shape[1]}x{disp.shape[0]} does not match "
                                       f"image {rec.left} ({left.shape[1]}x{left.shape[0]})")
                sample[key] = torch.from_numpy(disp)[None]
                files.append(str(path))
        if "disp" in sample:
            sample["valid"] = torch.isfinite(sample["disp"])
        else:
            img = sample["left"]
            # all bands exactly 0 is the fill value of satellite products; non-finite is never data
            sample["valid"] = (torch.isfinite(img).all(0, keepdim=True) & (img != 0).any(0, keepdim=True))
        n_bands, bit_depth = left.shape[2], bit_depth_of(left.dtype, self._declared_bit_depth)
        nodata = self.nodata
        sample["meta"] = {
            "id": rec.id, "dataset": self.kind, "city": rec.city, "sensor": rec.sensor,
            "files": ";".join(files), "bit_depth": int(bit_depth), "bands": int(n_bands), "dtype": left.dtype.name,
            "nodata": float("nan") if nodata is None else float(nodata),
        }
        return sample

    def __getitem__(self, index: int) -> Sample:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {n} samples")
        index %= n
        for step in range(n):
            i = (index + step) % n
            if i in self._empty:
                continue
            sample = self.load_raw(i)
            if bool(sample["valid"].any()):
                return self.transform(sample) if self.transform is not None else sample
            self._empty.add(i)
            warnings.warn(f"{self.spec}: sample {sample['meta']['id']} ({sample['meta']['files'].split(';')[0]}) "
                          f"has no valid pixel; skipped (returning the next sample)", RuntimeWarning, stacklevel=2)
        raise RsadaptError(f"{self.spec}: every sample is entirely nodata")


class GeneratedDataset(StereoDataset):
    """A dataset whose samples are generated from an index (seed + index), not read from records:
    ``indices`` are the sample numbers; a subset keeps the numbers it selects."""

    def __init__(self, count: int, **kwargs) -> None:
        super().__init__([], **kwargs)
        self.indices = list(range(count))

    def __len__(self) -> int:
        return len(self.indices)

    def subset(self, indices):
        view = super().subset([])
        view.indices = [self.indices[i] for i in indices]
        return view

    @property
    def has_disparity(self) -> bool:
        return self.gt and len(self) > 0


def nodata_value(value, where: str):
    """Parse a nodata option: a number, ``inf``/``-inf``, ``nan`` or ``none``."""
    if value is None or isinstance(value, (int, float)):
        return value
    text = str(value).strip().lower()
    if text in ("none", ""):
        return None
    try:
        out = float(text)
    except ValueError:
        raise RsadaptError(f"{where}: nodata must be a number, inf, nan or none, got {value!r}") from None
    return out if math.isnan(out) or math.isinf(out) or not out.is_integer() else out
