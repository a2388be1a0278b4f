"""The GeoTIFF tags rsadapt carries from inputs to outputs (georeference, RPCs, GDAL metadata and nodata)
and the header summary of an image: a leaf module that both raster engines (``tiff``, ``gdal``) import."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import RsadaptError

# GeoTIFF (and GDAL's metadata, nodata and RPC) tags carried from inputs to outputs: code -> (name, TIFF data type).
GEO_TAGS: dict[int, tuple[str, str]] = {
    33550: ("ModelPixelScale", "d"),
    33922: ("ModelTiepoint", "d"),
    34264: ("ModelTransformation", "d"),
    34735: ("GeoKeyDirectory", "H"),
    34736: ("GeoDoubleParams", "d"),
    34737: ("GeoAsciiParams", "s"),
    42112: ("GDAL_METADATA", "s"),
    42113: ("GDAL_NODATA", "s"),
    50844: ("RPCCoefficient", "d"),
}
_GEO_CODES = {name: code for code, (name, _) in GEO_TAGS.items()}
GDAL_NODATA = 42113


@dataclass
class ImageInfo:
    """What a file holds, read from its header where the format allows (TIFF, PNG, PFM, NPZ)."""

    height: int
    width: int
    bands: int
    dtype: str
    bit_depth: int
    georef: dict[str, Any] = field(default_factory=dict)
    nodata: float | None = None  # from a GDAL_NODATA tag, when present
    format: str = ""


def _tag_value(tag) -> Any:
    value = tag.value
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if isinstance(value, str):
        return value.rstrip("\x00")
    if isinstance(value, (tuple, list)):
        return [v.item() if hasattr(v, "item") else v for v in value]
    return value.item() if hasattr(value, "item") else value


def georef_of_page(page) -> dict[str, Any]:
    out = {}
    for code, (name, _) in GEO_TAGS.items():
        tag = page.tags.get(code)
        if tag is not None:
            out[name] = _tag_value(tag)
    return out


def georef_extratags(georef: dict[str, Any] | None, *, nodata: float | None = None) -> list[tuple]:
    """tifffile ``extratags`` writing ``georef`` (names or codes as keys) and, when given, ``nodata``."""
    tags: dict[int, Any] = {}
    for key, value in (georef or {}).items():
        code = key if isinstance(key, int) else _GEO_CODES.get(key)
        if code not in GEO_TAGS:
            raise RsadaptError(f"unknown georeference tag {key!r} (known: {', '.join(_GEO_CODES)})")
        tags[code] = value
    if nodata is not None:
        tags[GDAL_NODATA] = format_nodata(nodata)
    out = []
    for code, value in sorted(tags.items()):
        dtype = GEO_TAGS[code][1]
        if dtype == "s":
            out.append((code, "s", 0, str(value), True))
        else:
            values = tuple(value) if isinstance(value, (list, tuple, np.ndarray)) else (value,)
            out.append((code, dtype, len(values), values, True))
    return out


def format_nodata(nodata: float) -> str:
    """GDAL's textual nodata: ``-999``, ``0.5``, ``nan``, ``inf``."""
    v = float(nodata)
    if math.isfinite(v) and v == int(v):
        return str(int(v))
    return repr(v)
