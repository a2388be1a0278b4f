"""Light the scene and render it through two affine (satellite) cameras into an epipolar pair.

In the rectified frame a ground point at column x with height Z' (pixels above the reference plane)
projects to column ``x + a·Z'`` of a view, ``a`` being the tangent of that view's incidence along the
epipolar line (rows are shared). Hence d = u_left − u_right = (a_left − a_right)·Z': the signed
disparity is proportional to height. Along each row the visible point of a view column is the first
crossing of the surface profile by the viewing ray; with ``a > 0`` it is found by inverting the running
maximum of ``x + a·Z'(x)`` (one ``searchsorted`` over all rows), mirrored for ``a < 0``.
"""
from __future__ import annotations

import numpy as np

from .presets import SPECTRA

SKY = np.array([0.36, 0.33, 0.29, 0.26, 0.23, 0.21, 0.19, 0.19], np.float32)   # diffuse skylight, bluish
HAZE = np.array([0.060, 0.050, 0.036, 0.030, 0.026, 0.020, 0.014, 0.012], np.float32)  # path radiance


def cast_shadows(height_px: np.ndarray, sun_azimuth: float, sun_elevation: float) -> np.ndarray:
    """True where the sun is hidden: a surface higher than the sun ray lies towards the sun."""
    H, W = height_px.shape
    tan_e = np.tan(sun_elevation)
    dy, dx = -np.cos(sun_azimuth), np.sin(sun_azimuth)  # image rows grow southwards
    reach = int(min(160, np.ceil((height_px.max() - height_px.min()) / tan_e))) + 1
    pad = reach + 1
    padded = np.pad(height_px, pad, mode="edge")
    shadow = np.zeros((H, W), bool)
    t = 1.0
    while t <= reach:
        oy, ox = int(round(t * dy)), int(round(t * dx))
        window = padded[pad + oy: pad + oy + H, pad + ox: pad + ox + W]
        shadow |= window > height_px + t * tan_e
        t += 1.0 if t < 24 else (2.0 if t < 64 else 4.0)  # far occluders are tall: coarser steps suffice
    return shadow


def radiance(dsm_m, material, albedo, gsd, sun_azimuth, sun_elevation, bands, spectra=SPECTRA):
    """Top-of-atmosphere-like radiance (reflectance units) of the ground grid in the given band indices
    (list of indices into the 8 bands, or a weight vector for a panchromatic band)."""
    gy, gx = np.gradient(dsm_m / gsd)
    sun = np.array([np.sin(sun_azimuth) * np.cos(sun_elevation), -np.cos(sun_azimuth) * np.cos(sun_elevation),
                    np.sin(sun_elevation)], np.float32)
    norm = np.sqrt(gx * gx + gy * gy + 1)
    lambert = np.clip((-gx * sun[0] - gy * sun[1] + sun[2]) / norm, 0, None) / sun[2]
    shadow = cast_shadows(dsm_m / gsd, sun_azimuth, sun_elevation)
    direct = np.where(shadow, 0.0, lambert).astype(np.float32)
    if isinstance(bands, np.ndarray):  # panchromatic: weighted sum of the bands
        refl = (spectra @ bands)[material][..., None] * albedo[..., None]
        light = direct[..., None] * 0.78 + float(SKY @ bands)
        return (refl * light + float(HAZE @ bands)).astype(np.float32), shadow
    refl = spectra[:, bands][material] * albedo[..., None]
    return (refl * (direct[..., None] * 0.78 + SKY[bands]) + HAZE[bands]).astype(np.float32), shadow


def _first_crossing(profile: np.ndarray, a: float, targets: np.ndarray):
    """For each row and target column u (a ≥ 0): the fractional ground column x* and height Z'* of
    the first surface point the ray ``x + a·Z' = u`` meets, and the segment's left sample index."""
    rows, width = profile.shape
    u = np.arange(width, dtype=np.float64)[None] + a * profile.astype(np.float64)
    front = np.maximum.accumulate(u, axis=1)
    span = float(front.max() - front.min()) + 4 * width + 1.0
    offset = (np.arange(rows, dtype=np.float64) * span)[:, None]
    flat = (front + offset).ravel()
    j = np.searchsorted(flat, (targets + offset).ravel(), side="left").reshape(targets.shape)
    j = np.clip(j - (np.arange(rows) * width)[:, None], 1, width - 1)
    u1 = np.take_along_axis(u, j, 1)
    u0 = np.take_along_axis(u, j - 1, 1)
    frac = np.clip((targets - u0) / np.maximum(u1 - u0, 1e-9), 0, 1)
    z0 = np.take_along_axis(profile, j - 1, 1)
    z1 = np.take_along_axis(profile, j, 1)
    return (j - 1 + frac), (z0 + frac * (z1 - z0)), j - 1


def visible_surface(profile: np.ndarray, a: float, targets: np.ndarray):
    """:func:`_first_crossing` for either sign of ``a`` (mirroring the rows for a < 0)."""
    if a >= 0:
        return _first_crossing(profile, a, targets)
    width = profile.shape[1]
    x, z, j = _first_crossing(profile[:, ::-1], -a, (width - 1) - targets)
    return (width - 1) - x, z, (width - 2) - j


def visible_from(profile: np.ndarray, a: float, x: np.ndarray, z: np.ndarray, tol: float = 0.02) -> np.ndarray:
    """Whether the surface points (x, z) are seen by the view with slope ``a`` (no point in front)."""
    width = profile.shape[1]
    u = np.arange(width, dtype=np.float64)[None] + a * profile
    point = x + a * z
    if a >= 0:
        front = np.maximum.accumulate(u, axis=1)
        k = np.clip(np.floor(x).astype(int), 0, width - 1)
        return point >= np.take_along_axis(front, k, 1) - tol
    back = np.minimum.accumulate(u[:, ::-1], axis=1)[:, ::-1]
    k = np.clip(np.ceil(x).astype(int), 0, width - 1)
    return point <= np.take_along_axis(back, k, 1) + tol


def facade_texture(height_above_m, rows, building_gain, gsd):
    """Walls: a floor/window pattern (3 m storeys, 2.6 m bays) in the wall's own coordinates."""
    storey = np.mod(height_above_m, 3.0)
    bay = np.mod(rows * gsd, 2.6)
    window = (storey > 1.0) & (storey < 2.3) & (bay > 0.5) & (bay < 1.9)
    return np.where(window, 0.45, 1.0) * building_gain
