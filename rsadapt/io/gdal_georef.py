"""Georeference between GDAL's model (CRS, transform or GCPs, RPCs, metadata) and the dict of GeoTIFF tags
rsadapt carries (:func:`rsadapt.io.read_georef`), through a 1×1 GeoTIFF held in memory."""
from __future__ import annotations

import io as _bytesio
from typing import Any

import numpy as np

from .gdal_open import _OPEN_LOCK, _nodata, _quiet, open_dataset
from .tags import georef_extratags, georef_of_page

def _has_transform(ds) -> bool:
    return not (ds.transform.is_identity and ds.crs is None)


def _dataset_metadata(ds) -> dict[str, str]:
    """Dataset-level metadata worth carrying: not the TIFFTAG_* items GDAL maps onto baseline TIFF tags
    (ImageDescription, Software...), which describe the file rather than the scene."""
    return {k: v for k, v in ds.tags().items() if not k.startswith("TIFFTAG_")}


def geo_of_dataset(ds) -> dict[str, Any]:
    """What GDAL knows of a dataset's place on Earth: crs, transform, gcps, rpcs, metadata (absent keys = none)."""
    geo: dict[str, Any] = {}
    gcps, gcps_crs = ds.gcps
    if gcps:
        geo["gcps"], geo["gcps_crs"] = gcps, gcps_crs
    elif _has_transform(ds):
        geo["transform"] = ds.transform
        if ds.crs is not None:
            geo["crs"] = ds.crs
    if ds.crs is not None and "gcps" not in geo:
        geo["crs"] = ds.crs
    if ds.rpcs:
        geo["rpcs"] = ds.rpcs
    meta = _dataset_metadata(ds)
    if meta:
        geo["metadata"] = meta
    return geo


def _apply_geo(dst, geo: dict[str, Any]) -> None:
    if geo.get("gcps"):
        dst.gcps = (geo["gcps"], geo.get("gcps_crs"))
    else:
        if geo.get("crs") is not None:
            dst.crs = geo["crs"]
        if geo.get("transform") is not None:
            dst.transform = geo["transform"]
    if geo.get("rpcs"):
        dst.rpcs = geo["rpcs"]
    if geo.get("metadata"):
        dst.update_tags(**geo["metadata"])


def georef_of_dataset(ds) -> dict[str, Any]:
    """The GeoTIFF tags GDAL would write for ``ds`` (CRS, transform or GCPs, RPCs, metadata, nodata)."""
    geo = geo_of_dataset(ds)
    nodata = _nodata(ds)
    if not geo and nodata is None:
        return {}
    from rasterio.io import MemoryFile

    import tifffile

    with _quiet(), _OPEN_LOCK, MemoryFile() as mem:
        with mem.open(driver="GTiff", width=1, height=1, count=1, dtype="float64", nodata=nodata) as dst:
            _apply_geo(dst, geo)
        data = mem.read()
    with tifffile.TiffFile(_bytesio.BytesIO(data)) as tif:
        return georef_of_page(tif.pages[0])


def geo_of_georef(georef: dict[str, Any] | None) -> dict[str, Any]:
    """GDAL's reading (crs, transform / gcps, rpcs, metadata) of a GeoTIFF tag dict; nodata is left out."""
    georef = {k: v for k, v in (georef or {}).items() if k not in ("GDAL_NODATA", 42113)}
    if not georef:
        return {}
    import tifffile
    from rasterio.io import MemoryFile

    buf = _bytesio.BytesIO()
    tifffile.imwrite(buf, np.zeros((1, 1), np.uint8), photometric="minisblack", metadata=None, software=False,
                     extratags=georef_extratags(georef))
    with _quiet(), _OPEN_LOCK, MemoryFile(buf.getvalue()) as mem, mem.open() as ds:
        return geo_of_dataset(ds)


def crs_of_georef(georef: dict[str, Any] | None):
    """The CRS (a rasterio ``CRS``) a GeoTIFF tag dict places the image in — its own, or its GCPs' — or
    None when it has none (RPCs alone, a plain image). GDAL is loaded only for a dict with geo keys."""
    if not any(k in (georef or {}) for k in ("GeoKeyDirectory", 34735)):
        return None
    geo = geo_of_georef(georef)
    return geo.get("crs") if geo.get("crs") is not None else geo.get("gcps_crs")


def read_dataset_georef(path) -> dict[str, Any]:
    with open_dataset(path, "raster") as ds:
        return georef_of_dataset(ds)
