"""Epipolar tiles as CARS's resampling hands them to a dense-matching method, for the tests of plugins/rsadapt_cars:
xarray datasets with CARS's variables and attributes, disparity-range grid files read by CARS's own helpers,
and a pair with a known disparity."""
from __future__ import annotations

import cv2
import numpy as np
import rasterio
import xarray as xr
from cars.data_structures.cars_dict import CarsDict

H, W = 96, 256
MODEL = "hmsmnet_lite.us3d"  # range [-48, 48) in rsadapt's sign


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth random panchromatic texture in Pléiades-like float DN (200…1000)."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((height, width)).astype(np.float32), (0, 0), 1.2)
    base = (base - base.min()) / (base.max() - base.min())
    return (200 + 800 * base).astype(np.float32)


def pair(d_cars: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Left / right H×W images with the CARS disparity ``d_cars`` everywhere: right(x + d) = left(x)."""
    pad = abs(d_cars) + 8
    base = texture(H, W + 2 * pad, seed)
    left = base[:, pad:pad + W]
    right = base[:, pad - d_cars:pad - d_cars + W]
    assert np.array_equal(right[:, 100 + d_cars], left[:, 100])
    return left.copy(), right.copy()


def tile(image: np.ndarray, mask: np.ndarray | None = None, *, disp_range: tuple[int, int],
         bands: dict[str, np.ndarray] | None = None, margin: int = 0) -> xr.Dataset:
    """One epipolar tile as CARS's resampling hands it to a dense-matching method: ``margin`` columns on each
    side are margins (the tile's region of interest is the columns between them)."""
    bands = bands or {"b0": image}
    names = list(bands)
    im = np.stack([bands[n] for n in names]).astype(np.float32)
    msk = np.zeros(im.shape, np.int16)
    if mask is not None:
        msk[:] = (mask * 255).astype(np.int16)[None]
    ds = xr.Dataset({"im": (("band_im", "row", "col"), im), "msk": (("band_im", "row", "col"), msk)},
                    coords={"band_im": names, "row": np.arange(H), "col": np.arange(W)})
    ds.attrs.update({"valid_pixels": 0, "no_data_mask": 255, "full_epipolar_size": [W, H], "band_names": names,
                     "image_type": ["float32"] * len(names), "roi": np.array([margin, 0, W - margin, H]),
                     "roi_with_margins": np.array([0, 0, W, H]), "margins": np.array([-margin, 0, margin, 0]),
                     "disp_min": disp_range[0], "disp_max": disp_range[1]})
    return ds


def grids(tmp_path, low, high) -> CarsDict:
    """CARS's disparity-range grid files (per-pixel min / max, CARS sign) over the tile, step 32 px."""
    rows, cols = np.linspace(0, H - 1, 4), np.linspace(0, W - 1, 9)
    paths = {}
    for key, value in (("grid_min_path", low), ("grid_max_path", high)):
        data = np.broadcast_to(np.asarray(value, np.float32), (rows.size, cols.size)).astype(np.float32)
        path = tmp_path / f"{key}.tif"
        # a half-pixel offset: any transform but the identity (which GDAL reports as "not georeferenced")
        with rasterio.open(path, "w", driver="GTiff", width=cols.size, height=rows.size, count=1, dtype="float32",
                           transform=rasterio.Affine(1.0, 0.0, -0.5, 0.0, 1.0, -0.5)) as dst:
            dst.write(data, 1)
        paths[key] = str(path)
    return CarsDict({**paths, "row_range": rows, "col_range": cols, "step_row": 32, "step_col": 32,
                     "global_min": float(np.min(low)), "global_max": float(np.max(high))})
