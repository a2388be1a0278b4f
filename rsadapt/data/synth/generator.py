"""One synthetic satellite stereo pair: scene → lighting → two affine views → sensor."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ...errors import RsadaptError
from .presets import (DEFAULT_SENSOR, MATERIAL_INDEX, PAN_WEIGHTS, REGIONS, SEASONAL, SENSORS, SPECTRA,
                      SensorPreset)
from .render import HAZE, SKY, facade_texture, radiance, visible_from, visible_surface
from .scene import car_layer, make_scene

MARGIN = 48  # ground columns beyond each image side, so every view column sees scene content


@dataclass(frozen=True)
class Realism:
    """Departures from perfect consistency, as between two acquisition dates (all off by default)."""

    gain: float = 0.0       # max relative gain change of the right view
    gamma: float = 0.0      # max |log2 gamma| change of the right view
    season: bool = False    # vegetation in the right view is dry / harvested
    cars: float = 0.0       # cars move up to this many metres between the views

    def any(self) -> bool:
        return bool(self.gain or self.gamma or self.season or self.cars)


@dataclass
class SynthPair:
    left: np.ndarray            # H×W×C, uint8/uint16
    right: np.ndarray
    disp: np.ndarray            # H×W float32 left disparity (x_right = x_left − d), exact
    disp_right: np.ndarray      # H×W float32 right disparity (x_left = x_right + d_r)
    occlusion: np.ndarray       # H×W bool, left pixel hidden (or out of view) in the right image
    occlusion_right: np.ndarray
    region: str
    sensor: SensorPreset
    msi_left: np.ndarray | None = None
    msi_right: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def _band_spec(sensor: SensorPreset, msi: bool = False):
    if msi:
        return list(range(sensor.msi_bands))
    return list(sensor.bands) if sensor.bands else PAN_WEIGHTS


def _project(spectra: np.ndarray, bands) -> np.ndarray:
    return (spectra @ bands)[:, None] if isinstance(bands, np.ndarray) else spectra[:, bands]


def _sample(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    mx, my = map_x.astype(np.float32), map_y.astype(np.float32)
    chans = [cv2.remap(np.ascontiguousarray(image[..., i:i + 4]), mx, my, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE) for i in range(0, image.shape[2], 4)]
    chans = [c[..., None] if c.ndim == 2 else c for c in chans]
    return np.concatenate(chans, axis=2)


def _render_view(z_px, ortho, a, scene, bands, sun, size):
    """Image (reflectance units), visible height Z'* and ground column x* of one view."""
    rows = np.arange(size)[:, None].astype(np.float64)
    targets = MARGIN + np.broadcast_to(np.arange(size, dtype=np.float64)[None], (size, size))
    x, z, j = visible_surface(z_px, a, targets)
    image = _sample(ortho, x, np.broadcast_to(rows, x.shape))
    z0, z1 = np.take_along_axis(z_px, j, 1), np.take_along_axis(z_px, j + 1, 1)
    frac = x - j
    wall = (np.abs(z1 - z0) > 1.5) & (frac > 1e-3) & (frac < 1 - 1e-3)
    upper_all = np.where(z1 > z0, j + 1, j)
    wall &= np.take_along_axis(scene.building, upper_all, 1) > 0  # steep tree crowns are not walls
    if wall.any():
        r, c = np.nonzero(wall)
        upper = upper_all[r, c]
        mat = scene.material[r, upper]
        facing = np.sign(z1[r, c] - z0[r, c]) * -1.0  # wall normal along ±x
        light = np.clip(facing * sun[0], 0, None) / max(sun[2], 0.2) * 0.78
        height_m = (z[r, c] - np.minimum(z0[r, c], z1[r, c])) * scene.gsd
        gain = facade_texture(height_m, r, 0.8 * scene.albedo[r, upper], scene.gsd)
        refl = _project(SPECTRA, bands)[mat] * gain[:, None]
        sky, haze = (float(SKY @ bands), float(HAZE @ bands)) if isinstance(bands, np.ndarray) else (SKY[bands], HAZE[bands])
        image[r, c] = refl * (light[:, None] + np.asarray(sky) * 0.8) + haze
    return image, z, x


def _to_dn(image, sensor: SensorPreset, rng, gain=1.0, gamma=1.0, blur=None):
    peak = float(2 ** sensor.bit_depth - 1)
    sigma = sensor.blur_sigma if blur is None else blur
    out = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0 else image.copy()
    if out.ndim == 2:
        out = out[..., None]
    out = np.clip(out * np.float32(gain / sensor.exposure), 0, None)
    if gamma != 1.0:
        out **= np.float32(gamma)
    if sensor.noise > 0:  # shot-like noise: grows with the signal
        out += np.float32(sensor.noise) * rng.standard_normal(out.shape, dtype=np.float32) * np.sqrt(
            np.clip(out, 0.05, None) * np.float32(1 / 0.3))
    dtype = np.uint8 if sensor.bit_depth <= 8 else np.uint16
    return np.clip(np.rint(out * peak), 0, peak).astype(dtype)


def pick_region_sensor(region: str, sensor: str | None, seed: int) -> tuple[str, str]:
    """The presets a pair uses: ``mixed`` (or a comma list of regions) draws the region, and a missing
    sensor (or a comma list of sensors) draws the sensor, from the seed; a region alone takes its
    default sensor."""
    regions = list(REGIONS) if region == "mixed" else region.split(",")
    sensors = sensor.split(",") if sensor else None
    draw = np.random.default_rng([seed, 7])
    if region == "mixed" or len(regions) > 1:
        region = regions[int(draw.integers(len(regions)))]
        if sensors is None:
            sensors = list(SENSORS)
    if sensors is not None and len(sensors) > 1:
        sensor = sensors[int(draw.integers(len(sensors)))]
    elif sensors:
        sensor = sensors[0]
    if region not in REGIONS:
        raise RsadaptError(f"synth: unknown region preset {region!r} (known: {', '.join(REGIONS)}, mixed)")
    sensor = sensor or DEFAULT_SENSOR[region]
    if sensor not in SENSORS:
        raise RsadaptError(f"synth: unknown sensor preset {sensor!r} (known: {', '.join(SENSORS)})")
    return region, sensor


def generate_pair(region: str = "us-suburban", sensor: str | None = None, size: int = 512, seed: int = 0,
                  realism: Realism | None = None, msi: bool = False, sensor_changes: dict | None = None) -> SynthPair:
    """Generate one pair, deterministic in ``seed``. ``sensor_changes`` override sensor preset fields
    (e.g. ``{"noise": 0}``)."""
    region, sensor = pick_region_sensor(region, sensor, seed)
    if not isinstance(size, int) or size < 32:
        raise RsadaptError(f"synth: size must be an integer ≥ 32, got {size!r}")
    preset, sens = REGIONS[region], SENSORS[sensor]
    if sensor_changes:
        sens = replace(sens, **sensor_changes)
    realism = realism or Realism()
    rng = np.random.default_rng(seed)
    scene = make_scene(rng, preset, (size, size + 2 * MARGIN), sens.gsd)

    lo, hi = np.percentile(scene.dsm, [1, 99.5])
    z_ref = 0.5 * (lo + hi)  # mid-height reference plane: disparities of both signs
    z_px = ((scene.dsm - z_ref) / sens.gsd).astype(np.float64)
    base_to_height = rng.uniform(*sens.base_to_height)
    split = rng.uniform(0.3, 0.7)
    reach = np.abs(z_px).max() * base_to_height * max(split, 1 - split)
    if reach > MARGIN - 2:
        base_to_height *= (MARGIN - 2) / reach
    a_left, a_right = base_to_height * split, -base_to_height * (1 - split)

    sun_az, sun_el = rng.uniform(0.55, 1.15) * np.pi, np.deg2rad(rng.uniform(35, 65))
    sun = np.array([np.sin(sun_az) * np.cos(sun_el), -np.cos(sun_az) * np.cos(sun_el), np.sin(sun_el)])
    car_move = rng.uniform(-realism.cars, realism.cars, len(scene.cars["rows"])) if realism.cars else None
    gain = 1 + rng.uniform(-realism.gain, realism.gain)
    gamma = 2.0 ** rng.uniform(-realism.gamma, realism.gamma)
    noise_seed = rng.integers(2 ** 31)

    def views(bands):
        ortho, _ = radiance(scene.dsm, scene.material, scene.albedo, sens.gsd, sun_az, sun_el, bands)
        haze = float(HAZE @ bands) if isinstance(bands, np.ndarray) else HAZE[bands]
        factor_l, _ = car_layer(scene)
        ortho_l = (ortho - haze) * factor_l[..., None] + haze
        ortho_r = ortho_l
        if realism.season:
            seasonal = scene.material.copy()
            for src, dst in SEASONAL.items():
                seasonal[scene.material == MATERIAL_INDEX[src]] = MATERIAL_INDEX[dst]
            ortho_r, _ = radiance(scene.dsm, seasonal, scene.albedo, sens.gsd, sun_az, sun_el, bands)
        if car_move is not None or realism.season:
            factor_r = car_layer(scene, car_move)[0] if car_move is not None else factor_l
            ortho_r = (ortho_r - haze) * factor_r[..., None] + haze
        img_l, z_l, x_l = _render_view(z_px, ortho_l, a_left, scene, bands, sun, size)
        img_r, z_r, x_r = _render_view(z_px, ortho_r, a_right, scene, bands, sun, size)
        return img_l, img_r, z_l, x_l, z_r, x_r

    bands = _band_spec(sens)
    img_l, img_r, z_l, x_l, z_r, x_r = views(bands)
    scale = a_left - a_right
    disp = (scale * z_l).astype(np.float32)
    disp_right = (scale * z_r).astype(np.float32)
    col_in_right = x_l + a_right * z_l - MARGIN
    col_in_left = x_r + a_left * z_r - MARGIN
    occlusion = ~visible_from(z_px, a_right, x_l, z_l) | (col_in_right < 0) | (col_in_right > size - 1)
    occlusion_right = ~visible_from(z_px, a_left, x_r, z_r) | (col_in_left < 0) | (col_in_left > size - 1)

    noise_rng = np.random.default_rng(noise_seed)
    left = _to_dn(img_l, sens, noise_rng)
    right = _to_dn(img_r, sens, noise_rng, gain=gain, gamma=gamma)
    pair = SynthPair(left, right, disp, disp_right, occlusion, occlusion_right, region, sens)
    if msi and sens.msi_bands:
        msi_sensor = replace(sens, blur_sigma=sens.blur_sigma * 2, bit_depth=11, bands=tuple(range(sens.msi_bands)),
                             exposure=0.45)
        m_l, m_r, *_ = views(_band_spec(sens, msi=True))
        pair.msi_left = _to_dn(m_l, msi_sensor, noise_rng)
        pair.msi_right = _to_dn(m_r, msi_sensor, noise_rng, gain=gain, gamma=gamma)
    pair.info = {"region": region, "sensor": sens.label, "sensor_preset": sensor, "gsd": sens.gsd,
                 "base_to_height": float(base_to_height), "a_left": float(a_left), "a_right": float(a_right),
                 "z_ref_m": float(z_ref), "sun_azimuth_deg": float(np.rad2deg(sun_az)),
                 "sun_elevation_deg": float(np.rad2deg(sun_el)), "seed": int(seed),
                 "building_fraction": float((scene.building[:, MARGIN:MARGIN + size] > 0).mean())}
    return pair
