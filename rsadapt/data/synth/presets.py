"""Region (city style) and sensor presets: the two domain axes of the study."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ...errors import RsadaptError

# Reflectance of each surface material in the 8 WorldView-3 bands
# (coastal 427, blue 478, green 546, yellow 608, red 659, red edge 724, NIR1 831, NIR2 908 nm).
MATERIALS = {
    "soil":      (0.11, 0.13, 0.155, 0.175, 0.19, 0.22, 0.25, 0.27),
    "grass":     (0.045, 0.055, 0.08, 0.075, 0.065, 0.20, 0.38, 0.40),
    "field":     (0.07, 0.09, 0.14, 0.16, 0.17, 0.23, 0.31, 0.32),
    "asphalt":   (0.07, 0.075, 0.08, 0.085, 0.09, 0.095, 0.10, 0.10),
    "concrete":  (0.21, 0.24, 0.27, 0.28, 0.29, 0.30, 0.31, 0.31),
    "roof_red":  (0.06, 0.07, 0.09, 0.16, 0.24, 0.27, 0.29, 0.30),
    "roof_gray": (0.14, 0.15, 0.16, 0.165, 0.17, 0.175, 0.18, 0.18),
    "roof_dark": (0.055, 0.06, 0.065, 0.07, 0.072, 0.075, 0.08, 0.08),
    "roof_brown": (0.08, 0.09, 0.11, 0.13, 0.15, 0.17, 0.19, 0.20),
    "roof_metal": (0.20, 0.24, 0.22, 0.18, 0.15, 0.16, 0.18, 0.18),
    "roof_white": (0.33, 0.36, 0.38, 0.39, 0.39, 0.39, 0.38, 0.38),
    "tree":      (0.03, 0.035, 0.06, 0.05, 0.035, 0.15, 0.34, 0.36),
    "dry_grass": (0.07, 0.08, 0.12, 0.15, 0.16, 0.21, 0.26, 0.27),
}
MATERIAL_NAMES = list(MATERIALS)
MATERIAL_INDEX = {name: i for i, name in enumerate(MATERIAL_NAMES)}
SPECTRA = np.array([MATERIALS[n] for n in MATERIAL_NAMES], dtype=np.float32)
# seasonal change (summer → autumn/dry) applied to the right view with ?season=1
SEASONAL = {"grass": "dry_grass", "tree": "field", "field": "soil"}


@dataclass(frozen=True)
class RegionPreset:
    """City style. Lengths in metres; heights from a log-normal (median, sigma) clipped to a range."""

    name: str
    code: str                        # tile-name prefix of exported datasets
    block: tuple[float, float]       # road spacing range
    road_width: tuple[float, float]
    lot: tuple[float, float, float, float]  # lot size range along/across the block (min u, max u, min v, max v)
    footprint: tuple[float, float]   # building fraction of its lot (per axis)
    occupancy: float                 # probability that a lot holds a building
    frontage_only: bool              # only lots along a road are built (rural)
    height_median: float
    height_sigma: float
    height_range: tuple[float, float]
    pitched: float                   # probability of a pitched (gable/hip) roof
    roof_materials: tuple[str, ...]
    ground: tuple[str, ...]          # materials of unbuilt lots
    trees_per_ha: float
    tree_clusters: bool
    terrain_relief: float            # std of the low-frequency terrain (m)
    fields: bool                     # agricultural parcels with crop rows


REGIONS = {
    "us-suburban": RegionPreset("us-suburban", "USS", (80, 130), (11, 15), (18, 28, 28, 40), (0.45, 0.7), 0.85,
                                False, 6.5, 0.25, (3.5, 12), 0.85,
                                ("roof_gray", "roof_dark", "roof_brown", "roof_red", "roof_dark"),
                                ("grass", "grass", "dry_grass"), 70, False, 1.5, False),
    "cn-dense": RegionPreset("cn-dense", "CND", (140, 220), (9, 22), (28, 45, 35, 55), (0.55, 0.8), 0.9,
                             False, 40.0, 0.45, (12, 110), 0.08,
                             ("concrete", "roof_gray", "roof_white", "roof_metal", "roof_gray"),
                             ("concrete", "asphalt", "grass"), 12, False, 2.0, False),
    "industrial": RegionPreset("industrial", "IND", (180, 300), (12, 18), (50, 110, 45, 90), (0.6, 0.85), 0.8,
                               False, 9.0, 0.25, (5, 18), 0.15,
                               ("roof_white", "roof_metal", "roof_gray", "roof_white", "concrete"),
                               ("asphalt", "concrete", "soil"), 4, False, 0.8, False),
    "rural": RegionPreset("rural", "RUR", (300, 480), (5, 7), (35, 60, 45, 70), (0.25, 0.4), 0.35,
                          True, 5.0, 0.2, (3, 9), 0.9,
                          ("roof_red", "roof_gray", "roof_brown", "roof_metal"),
                          ("field", "grass", "soil"), 25, True, 6.0, True),
}


@dataclass(frozen=True)
class SensorPreset:
    """Imaging chain: ground sampling distance, MTF blur, noise, bit depth and bands."""

    name: str
    label: str                # human name, stored as meta['sensor']
    gsd: float                # metres per pixel
    blur_sigma: float         # Gaussian MTF (px)
    noise: float              # noise std as a fraction of full scale
    bit_depth: int
    bands: tuple[int, ...]    # indices into the 8 WorldView-3 bands; () means panchromatic
    base_to_height: tuple[float, float]
    msi_bands: int = 0        # extra multispectral product written as _MSI (US3D layout)
    exposure: float = 0.45    # radiance mapped to full scale (8-bit products are stretched, as US3D's)


PAN_WEIGHTS = np.array([0.0, 0.12, 0.24, 0.22, 0.24, 0.18, 0.0, 0.0], dtype=np.float32)

SENSORS = {
    "wv3": SensorPreset("wv3", "WorldView-3", 0.31, 0.7, 0.006, 8, (4, 2, 1), (0.25, 0.45), msi_bands=8,
                         exposure=0.32),
    "gf7": SensorPreset("gf7", "GaoFen-7", 0.65, 0.9, 0.004, 16, (), (0.3, 0.5)),
    "superview": SensorPreset("superview", "SuperView-1", 0.5, 0.85, 0.008, 11, (4, 2, 1), (0.2, 0.4)),
    "geoeye": SensorPreset("geoeye", "GeoEye-1", 0.41, 0.75, 0.006, 11, tuple(range(8)), (0.2, 0.4)),
}
DEFAULT_SENSOR = {"us-suburban": "wv3", "cn-dense": "gf7", "industrial": "superview", "rural": "geoeye"}


def n_bands(sensor: SensorPreset) -> int:
    return len(sensor.bands) if sensor.bands else 1


def resolve_preset(text: str) -> tuple[str, str | None]:
    """``REGION``, ``REGION+SENSOR``, ``mixed`` or comma lists (``us-suburban,rural+wv3,geoeye``: each
    pair draws its region and sensor from the lists) → (region(s) or 'mixed', sensor(s) or None)."""
    region, _, sensor = text.partition("+")
    regions = [r.strip().lower() for r in region.split(",")]
    for r in regions:
        if (r != "mixed" or len(regions) > 1) and r not in REGIONS:
            raise RsadaptError(f"synth: unknown region preset {r!r} (known: {', '.join(REGIONS)}, mixed)")
    sensors = [s.strip().lower() for s in sensor.split(",")] if sensor else []
    for s in sensors:
        if s not in SENSORS:
            raise RsadaptError(f"synth: unknown sensor preset {s!r} (known: {', '.join(SENSORS)})")
    return ",".join(regions), (",".join(sensors) or None)


def sensor_with(sensor: SensorPreset, **changes) -> SensorPreset:
    return replace(sensor, **changes)
