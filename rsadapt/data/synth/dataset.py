"""``synth:PRESET[:N][:seed]``: pairs generated on the fly (sample i uses seed + i)."""
from __future__ import annotations

import numpy as np
import torch

from ...errors import RsadaptError
from ..base import GeneratedDataset, parse_band_selection
from .generator import Realism, generate_pair, pick_region_sensor
from .presets import REGIONS, SENSORS, n_bands, resolve_preset, sensor_with

DEFAULT_COUNT = 64
DEFAULT_SIZE = 512


def _chw(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(a.astype(np.float32), -1, 0)))


class SynthDataset(GeneratedDataset):
    """Procedural satellite pairs with exact left/right disparity and occlusion masks."""

    def __init__(self, region: str, sensor: str | None, count: int, seed: int, *, size: int, spec: str,
                 realism: Realism, sensor_changes: dict, bands=None, msi: bool = False,
                 cache: bool = False) -> None:
        super().__init__(count, kind="synth", spec=spec, nodata=None, bands=bands)
        self.msi = msi
        # Training revisits every pair each epoch: keep generated pairs (keyed by seed) when asked.
        self._cache: dict[int, dict] | None = {} if cache else None
        self.region, self.sensor_name, self.seed, self.size = region, sensor, seed, size
        self.realism, self.sensor_changes = realism, sensor_changes

    def _domain(self, i: int) -> tuple[str, str]:
        region, sensor = pick_region_sensor(self.region, self.sensor_name, self.seed + self.indices[i])
        return region, SENSORS[sensor].label

    def domains(self):
        return [self._domain(i) for i in range(len(self))]

    def _probe_first(self):
        if self._probe is None:
            _, sensor = pick_region_sensor(self.region, self.sensor_name, self.seed + self.indices[0])
            sens = sensor_with(SENSORS[sensor], **self.sensor_changes)
            count, bits = (sens.msi_bands, 11) if self.msi else (n_bands(sens), sens.bit_depth)
            self._probe = (len(self.band_selection) if self.band_selection else count, bits)
        return self._probe

    def load_raw(self, index: int) -> dict:
        seed = self.seed + self.indices[index]
        if self._cache is not None:
            if seed not in self._cache:
                self._cache[seed] = self._generate(seed)
            cached = self._cache[seed]
            return {k: (v.clone() if isinstance(v, torch.Tensor) else dict(v)) for k, v in cached.items()}
        return self._generate(seed)

    def _generate(self, seed: int) -> dict:
        pair = generate_pair(self.region, self.sensor_name, self.size, seed, self.realism, msi=self.msi,
                             sensor_changes=self.sensor_changes)
        left, right, bit_depth = pair.left, pair.right, pair.sensor.bit_depth
        if self.msi:
            if pair.msi_left is None:
                raise RsadaptError(f"{self.spec}: sensor {pair.sensor.name} has no multispectral product "
                                   f"(bands=msi needs wv3)")
            left, right, bit_depth = pair.msi_left, pair.msi_right, 11
        if self.band_selection is not None:
            if max(self.band_selection) >= left.shape[2]:
                raise RsadaptError(f"{self.spec}: sensor {pair.sensor.name} has {left.shape[2]} band(s); "
                                   f"cannot select bands {self.band_selection}")
            left, right = left[..., self.band_selection], right[..., self.band_selection]
        sample = {"left": _chw(left), "right": _chw(right)}
        if self.gt:
            sample["disp"] = torch.from_numpy(pair.disp)[None]
            sample["disp_right"] = torch.from_numpy(pair.disp_right)[None]
            sample["valid"] = torch.isfinite(sample["disp"])
        else:
            sample["valid"] = torch.ones((1, self.size, self.size), dtype=torch.bool)
        sample["occlusion"] = torch.from_numpy(pair.occlusion)[None]
        sample["occlusion_right"] = torch.from_numpy(pair.occlusion_right)[None]
        sample["meta"] = {"id": f"{REGIONS[pair.region].code}_{pair.sensor.name.upper()}_{seed:06d}",
                          "dataset": "synth", "city": pair.region, "sensor": pair.sensor.label, "files": "",
                          "bit_depth": bit_depth, "bands": int(left.shape[2]), "dtype": left.dtype.name,
                          "nodata": float("nan"),
                          "seed": seed}
        return sample


def parse_location(location: str) -> tuple[str, str | None, int, int]:
    parts = location.split(":")
    if len(parts) > 3:
        raise RsadaptError(f"synth: location {location!r} must be PRESET[:N][:seed]")
    region, sensor = resolve_preset(parts[0])
    try:
        count = int(parts[1]) if len(parts) > 1 and parts[1] else DEFAULT_COUNT
        seed = int(parts[2]) if len(parts) > 2 and parts[2] else 0
    except ValueError:
        raise RsadaptError(f"synth: N and seed in {location!r} must be integers") from None
    if count < 1:
        raise RsadaptError(f"synth: N must be ≥ 1 in {location!r}")
    return region, sensor, count, seed


def realism_from(opts) -> Realism:
    return Realism(gain=opts.pop_float("gain", 0.0), gamma=opts.pop_float("gamma", 0.0),
                   season=opts.pop_bool("season", False), cars=opts.pop_float("cars", 0.0))


def sensor_changes_from(opts) -> dict:
    changes = {}
    for key, name in (("noise", "noise"), ("blur", "blur_sigma"), ("gsd", "gsd")):
        value = opts.pop_float(key)
        if value is not None:
            if value < 0 or (key == "gsd" and value == 0):
                raise RsadaptError(f"{opts.spec}: option {key}={value} must be positive")
            changes[name] = value
    bits = opts.pop_int("bit_depth")
    if bits is not None:
        if bits not in (8, 11, 12, 16):
            raise RsadaptError(f"{opts.spec}: option bit_depth={bits} must be 8, 11, 12 or 16")
        changes["bit_depth"] = bits
    return changes


def open_synth(location: str, opts) -> SynthDataset:
    """Options: ``size`` (default 512), ``noise``, ``blur``, ``gsd``, ``bit_depth`` (sensor overrides),
    ``gain``, ``gamma``, ``season``, ``cars`` (multi-date realism), ``bands`` (indices, or ``msi`` for
    the 8-band 11-bit product of ``wv3``), ``cache=1`` (keep generated pairs in memory: epochs after
    the first cost no generation)."""
    region, sensor, count, seed = parse_location(location)
    size = opts.pop_int("size", DEFAULT_SIZE, minimum=32)
    realism = realism_from(opts)
    changes = sensor_changes_from(opts)
    opts.pop("nodata")  # generated ground truth has no holes; accepted for uniform specs
    bands_opt = opts.pop("bands")
    msi = bands_opt is not None and bands_opt.lower() == "msi"
    bands = None if msi else parse_band_selection(bands_opt, opts.spec)
    if msi and sensor is not None and not SENSORS[sensor].msi_bands:
        raise RsadaptError(f"{opts.spec}: sensor {sensor} has no multispectral product (bands=msi needs wv3)")
    cache = opts.pop_bool("cache", False)
    return SynthDataset(region, sensor, count, seed, size=size, spec=opts.spec, realism=realism,
                        sensor_changes=changes, bands=bands, msi=msi, cache=cache)
