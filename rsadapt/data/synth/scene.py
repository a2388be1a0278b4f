"""Procedural scene on a ground grid: DSM (metres), material map and albedo modulation.

Everything is vectorised over pixels: roads come from a rotated grid, buildings from a lot subdivision
of each block (one random draw per lot), trees and cars from nearest-seed labels of a distance
transform — no per-object Python loop, so a 512² scene takes a few tens of milliseconds.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .presets import MATERIAL_INDEX, RegionPreset

M = MATERIAL_INDEX


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, unit-std smooth noise with features about ``cell`` pixels wide (bicubic value noise)."""
    h, w = shape
    coarse = rng.standard_normal((max(2, round(h / cell) + 1), max(2, round(w / cell) + 1)), dtype=np.float32)
    out = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return (out - out.mean()) / (out.std() + 1e-6)


def fbm(rng: np.random.Generator, shape, cell: float, octaves: int = 4, persistence: float = 0.5) -> np.ndarray:
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        out += amp * smooth_noise(rng, shape, max(cell, 1.5))
        total += amp * amp
        amp *= persistence
        cell /= 2
    return out / np.sqrt(total)


@dataclass
class Scene:
    dsm: np.ndarray          # H×W float32, metres
    ground: np.ndarray       # H×W terrain height (m), for facade heights
    material: np.ndarray     # H×W uint8 index into presets.SPECTRA
    albedo: np.ndarray       # H×W float32 multiplicative brightness (per object and fine texture)
    building: np.ndarray     # H×W int32 building id (0 = none)
    cars: dict               # car layer parameters, re-drawn per view for moving cars
    gsd: float


def _lot_ids(*keys: np.ndarray) -> tuple[np.ndarray, int]:
    key = np.zeros(keys[0].shape, np.int64)
    for k in keys:
        key = key * 4099 + (k.astype(np.int64) + 2048)
    uniq, inverse = np.unique(key.ravel(), return_inverse=True)
    return inverse.reshape(key.shape), len(uniq)


def _seed_labels(centers: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Distance (px) to the nearest seed and that seed's index (−1 where no seed)."""
    seeds = np.ones(shape, np.uint8)
    if len(centers) == 0:
        return np.full(shape, 1e9, np.float32), np.full(shape, -1, np.int64)
    rows, cols = centers[:, 0].astype(int), centers[:, 1].astype(int)
    seeds[rows, cols] = 0
    dist, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # labels number the zero pixels in raster order; map them back to our seed order
    order = np.argsort(rows * shape[1] + cols, kind="stable")
    lut = np.concatenate([[-1], order]).astype(np.int64)
    return dist, lut[labels]


@dataclass
class _Grid:
    """The rotated road grid, in metres: ``u``/``v`` along the two street directions, ``lu``/``lv`` the
    position inside the block past the road, ``road`` the road pixels."""

    theta: float
    u: np.ndarray
    v: np.ndarray
    bu: np.ndarray
    bv: np.ndarray
    lu: np.ndarray
    lv: np.ndarray
    road: np.ndarray
    road_w: float
    inner_u: float
    inner_v: float


@dataclass
class _Lots:
    """Each block cut into lots (``lot``: the pixel's lot index), and the building each lot holds."""

    lot: np.ndarray
    n_lots: int
    occupied_px: np.ndarray
    du: np.ndarray            # position relative to the building centre (m)
    dv: np.ndarray
    hu: np.ndarray            # building half sizes (m)
    hv: np.ndarray
    inside: np.ndarray        # building pixels
    big_flat: np.ndarray      # large flat roofs …
    units: np.ndarray         # … and where their rooftop units stand
    height: np.ndarray        # building height above the terrain (m), 0 off buildings
    building: np.ndarray      # building id (0 = none)


def make_scene(rng: np.random.Generator, region: RegionPreset, shape: tuple[int, int], gsd: float) -> Scene:
    """One scene; the random draws happen in the order of the steps below (a seed's scene never changes)."""
    grid = _road_grid(rng, region, shape, gsd)
    terrain = region.terrain_relief * fbm(rng, shape, 220 / gsd, octaves=3)
    terrain -= terrain.min()
    lots = _buildings(rng, region, grid)
    material = _materials(rng, region, grid, lots)
    albedo, lane_centre = _object_albedo(rng, region, grid, lots, material)
    surface = _trees(rng, region, grid, lots, material, albedo, gsd)
    _fine_texture(rng, lots.inside, albedo, gsd)
    cars = _cars(rng, grid, lane_centre, gsd)
    dsm = (terrain + surface).astype(np.float32)
    return Scene(dsm, terrain.astype(np.float32), material, albedo.astype(np.float32), lots.building, cars, gsd)


def _road_grid(rng, region: RegionPreset, shape, gsd: float) -> _Grid:
    """Roads on a rotated grid; block sizes vary per row/column of blocks."""
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32) * gsd  # metres
    theta = float(rng.uniform(0, np.pi / 2))
    ct, st = float(np.cos(theta)), float(np.sin(theta))
    u = xx * ct + yy * st + float(rng.uniform(0, 1000))
    v = -xx * st + yy * ct + float(rng.uniform(0, 1000))
    bu_len = float(rng.uniform(*region.block))
    bv_len = float(rng.uniform(*region.block) * rng.uniform(0.6, 1.0))
    road_w = float(rng.uniform(*region.road_width))
    bu, bv = np.floor(u / bu_len), np.floor(v / bv_len)
    lu, lv = u - bu * bu_len, v - bv * bv_len  # position inside the block (m)
    road = (lu < road_w) | (lv < road_w)
    return _Grid(theta, u, v, bu, bv, lu - road_w, lv - road_w, road, road_w, bu_len - road_w, bv_len - road_w)


def _buildings(rng, region: RegionPreset, grid: _Grid) -> _Lots:
    """Lots (one random draw per lot decides its building), footprints, heights and roofs."""
    lu, lv = grid.lu, grid.lv
    lot_u = float(rng.uniform(region.lot[0], region.lot[1]))
    lot_v = float(rng.uniform(region.lot[2], region.lot[3]))
    nu, nv = max(1.0, round(grid.inner_u / lot_u)), max(1.0, round(grid.inner_v / lot_v))
    lot_u, lot_v = grid.inner_u / nu, grid.inner_v / nv
    iu, iv = np.floor(lu / lot_u), np.floor(lv / lot_v)
    pu, pv = lu - (iu + 0.5) * lot_u, lv - (iv + 0.5) * lot_v  # position relative to the lot centre
    lot, n_lots = _lot_ids(grid.bu, grid.bv, iu, iv)
    occupied = rng.random(n_lots) < region.occupancy
    if region.frontage_only:
        frontage = (iv == 0) | (iv == nv - 1)
        occupied_px = occupied[lot] & frontage
    else:
        occupied_px = occupied[lot]
    half_u = 0.5 * lot_u * rng.uniform(*region.footprint, n_lots)
    half_v = 0.5 * lot_v * rng.uniform(*region.footprint, n_lots)
    off_u = (0.5 * lot_u - half_u) * rng.uniform(-0.6, 0.6, n_lots)
    off_v = (0.5 * lot_v - half_v) * rng.uniform(-0.6, 0.6, n_lots)
    du, dv = pu - off_u[lot], pv - off_v[lot]
    hu, hv = half_u[lot], half_v[lot]
    inside = occupied_px & ~grid.road & (np.abs(du) < hu) & (np.abs(dv) < hv) & (lu > 0) & (lv > 0)

    heights = np.clip(rng.lognormal(np.log(region.height_median), region.height_sigma, n_lots), *region.height_range)
    roof_kind = np.where(rng.random(n_lots) < region.pitched, rng.integers(1, 3, n_lots), 0)  # 0 flat 1 gable 2 hip
    pitch = np.tan(np.deg2rad(rng.uniform(22, 38, n_lots)))
    gable_across_v = hv <= hu  # ridge along the long side
    across = np.where(gable_across_v, hv - np.abs(dv), hu - np.abs(du))
    gable = pitch[lot] * np.clip(across, 0, None)
    hip = pitch[lot] * np.clip(np.minimum(hv - np.abs(dv), hu - np.abs(du)), 0, None)
    kind = roof_kind[lot]
    roof = np.where(kind == 1, gable, np.where(kind == 2, hip, 0.0))
    # flat roofs get a parapet, large ones rooftop units — texture and height detail for matching
    flat_edge = (kind == 0) & ((hu - np.abs(du) < 0.6) | (hv - np.abs(dv) < 0.6))
    roof = roof + np.where(flat_edge, 0.8, 0.0)
    # rooftop units (HVAC, stair housings) on large flat roofs, on a per-building random grid
    big_flat = (kind == 0) & (np.minimum(hu, hv) > 8)
    grid_m = rng.uniform(7, 14, n_lots)[lot]
    units = (np.mod(du + hu, grid_m) < 2.2) & (np.mod(dv + hv, grid_m * 1.3) < 3.0)
    units &= (hu - np.abs(du) > 2.5) & (hv - np.abs(dv) > 2.5) & (rng.random(n_lots) < 0.7)[lot]
    roof = roof + np.where(big_flat & units, rng.uniform(1.0, 2.5, n_lots)[lot], 0.0)
    height = np.where(inside, heights[lot] + roof, 0.0).astype(np.float32)
    building = np.where(inside, lot + 1, 0).astype(np.int32)
    return _Lots(lot, n_lots, occupied_px, du, dv, hu, hv, inside, big_flat, units, height, building)


def _materials(rng, region: RegionPreset, grid: _Grid, lots: _Lots) -> np.ndarray:
    """Material index per pixel: roads, fields or yards and driveways, roofs, rooftop units."""
    road, lot, inside = grid.road, lots.lot, lots.inside
    roof_mats = np.array([M[m] for m in region.roof_materials])
    ground_mats = np.array([M[m] for m in region.ground])
    lot_roof = roof_mats[rng.integers(0, len(roof_mats), lots.n_lots)]
    lot_ground = ground_mats[rng.integers(0, len(ground_mats), lots.n_lots)]
    material = np.where(road, M["asphalt"], lot_ground[lot]).astype(np.uint8)
    if region.fields:
        field_id, n_fields = _lot_ids(np.floor(grid.u / rng.uniform(60, 120)), np.floor(grid.v / rng.uniform(80, 160)))
        crop = np.array([M["field"], M["grass"], M["soil"], M["dry_grass"]])[rng.integers(0, 4, n_fields)]
        material = np.where(road, M["soil"] if grid.road_w < 8 else M["asphalt"], crop[field_id]).astype(np.uint8)
    else:  # driveways / paved yards between building and street
        paved = (~road) & (np.abs(lots.du) < 0.35 * lots.hu) & (np.abs(lots.dv) > lots.hv) & (lots.dv < 0) \
            & lots.occupied_px
        material[paved & (lot_ground[lot] != M["asphalt"])] = M["concrete"]
    material[inside] = lot_roof[lot][inside]
    material[inside & lots.big_flat & lots.units] = M["roof_gray"]
    return material


def _object_albedo(rng, region: RegionPreset, grid: _Grid, lots: _Lots, material: np.ndarray):
    """Brightness per lot/roof, crop rows, lane markings on wide roads; returns the albedo and the lane
    centre lines (``None`` on narrow roads: the cars avoid them)."""
    albedo = np.ones(material.shape, np.float32)
    albedo *= (1 + 0.12 * rng.standard_normal(lots.n_lots).astype(np.float32))[lots.lot]
    if region.fields:
        rows = 1 + 0.1 * np.sin(2 * np.pi * (grid.u * 0.7 + grid.v * 0.3) / rng.uniform(2.5, 5))
        albedo *= np.where(material == M["field"], rows, 1).astype(np.float32)
    centre = None
    if grid.road_w >= 9:
        road_w = grid.road_w
        centre = (np.abs(grid.lu + road_w / 2) < 0.15) | (np.abs(grid.lv + road_w / 2) < 0.15)
        dashes = (np.mod(grid.u + grid.v, 9) < 4.5)
        albedo = np.where(grid.road & centre & dashes, 2.4, albedo)
    return albedo, centre


def _trees(rng, region: RegionPreset, grid: _Grid, lots: _Lots, material: np.ndarray, albedo: np.ndarray,
           gsd: float) -> np.ndarray:
    """Tree seeds on unbuilt land, crowns as domes around the nearest seed; marks them in ``material``
    and ``albedo`` (in place) and returns the surface height above the terrain (buildings and crowns)."""
    shape = material.shape
    H, W = shape
    inside, road, building_h = lots.inside, grid.road, lots.height
    area_ha = H * W * gsd * gsd / 1e4
    n_trees = rng.poisson(region.trees_per_ha * area_ha)
    if region.tree_clusters and n_trees:
        n_c = max(1, n_trees // 25)
        cc = rng.uniform(0, 1, (n_c, 2)) * (H, W)
        pick = rng.integers(0, n_c, n_trees)
        centers = cc[pick] + rng.normal(0, 18 / gsd, (n_trees, 2))
    else:
        centers = rng.uniform(0, 1, (n_trees, 2)) * (H, W)
    centers = np.clip(centers, 0, (H - 1, W - 1)).astype(int)
    keep = ~inside[centers[:, 0], centers[:, 1]] & ~road[centers[:, 0], centers[:, 1]]
    centers = centers[keep]
    dist, label = _seed_labels(centers, shape)
    radius = rng.uniform(2.0, 5.5, len(centers)) / gsd
    tree_h = rng.uniform(5, 14, len(centers))
    r = radius[label] if len(centers) else np.ones(shape)
    crown = np.where((label >= 0) & (dist < r),
                     (tree_h[label] if len(centers) else 0) * np.sqrt(np.clip(1 - (dist / r) ** 2, 0, 1)) ** 0.7, 0)
    tree = (crown > building_h + 0.5) & (crown > 1.0)
    tree &= ~road | (rng.random() < 0.5)  # some crowns overhang streets
    surface = np.where(tree, np.maximum(crown, building_h), building_h)
    material[tree] = M["tree"]
    albedo[tree] *= (1 + 0.25 * smooth_noise(rng, shape, 1.0 / gsd))[tree]
    return surface


def _fine_texture(rng, inside: np.ndarray, albedo: np.ndarray, gsd: float) -> None:
    """Grain at a few scales on every surface, so the pair is matchable (in place). The finest grain is
    slightly smoothed: a real scene has no energy above the sensor's Nyquist."""
    shape = albedo.shape
    grain = cv2.GaussianBlur(rng.standard_normal(shape, dtype=np.float32), (0, 0), 0.6)
    stain = np.where(inside, 0.04, 0.10).astype(np.float32)  # roofs are evenly coloured, ground is patchy
    albedo *= 1 + stain * fbm(rng, shape, 6 / gsd, octaves=3) + 0.12 * grain
    np.clip(albedo, 0.2, 4.0, out=albedo)


def _cars(rng, grid: _Grid, lane_centre: np.ndarray | None, gsd: float) -> dict:
    """Car seeds along the road lanes; drawn per view by :func:`car_layer`, so ``?cars`` moves them."""
    W = grid.road.shape[1]
    lane = grid.road & ~lane_centre if lane_centre is not None else grid.road
    lane_px = np.flatnonzero(lane.ravel())
    n_cars = min(len(lane_px), rng.poisson(0.0035 * len(lane_px) * gsd * gsd))
    car_idx = rng.choice(lane_px, n_cars, replace=False) if n_cars else np.zeros(0, int)
    return {"rows": car_idx // W, "cols": car_idx % W, "colour": rng.choice([3.5, 0.4, 2.0, 1.2], n_cars),
            "angle": grid.theta + (np.pi / 2) * (rng.random(n_cars) < 0.5)}


def car_layer(scene: Scene, shift_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Albedo factor and mask of the cars, optionally moved ``shift_m`` metres along their heading."""
    H, W = scene.dsm.shape
    cars = scene.cars
    if len(cars["rows"]) == 0:
        return np.ones((H, W), np.float32), np.zeros((H, W), bool)
    ang = cars["angle"]
    s = np.zeros(len(ang)) if shift_m is None else shift_m
    rows = np.clip(cars["rows"] + s * np.sin(ang) / scene.gsd, 0, H - 1)
    cols = np.clip(cars["cols"] + s * np.cos(ang) / scene.gsd, 0, W - 1)
    centers = np.stack([rows, cols], 1)
    dist, label = _seed_labels(centers, (H, W))
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    lab = np.clip(label, 0, None)
    dy, dx = yy - rows[lab], xx - cols[lab]
    a = ang[lab]
    along = (dx * np.cos(a) + dy * np.sin(a)) * scene.gsd
    across = (-dx * np.sin(a) + dy * np.cos(a)) * scene.gsd
    mask = (label >= 0) & (np.abs(along) < 2.2) & (np.abs(across) < 0.9)
    return np.where(mask, cars["colour"][lab], 1.0).astype(np.float32), mask
