"""Reading any supported file, the format chosen by its suffix (tiff.py, png.py, pfm.py, gdal.py hold the
formats): images as H×W×C, disparities as float32 H×W with NaN where invalid."""
from __future__ import annotations

import math
import zipfile

import numpy as np

from ..errors import RsadaptError
from ._common import (GDAL_SUFFIXES, JPEG_SUFFIXES, NUMPY_SUFFIXES, PFM_SUFFIXES, PNG_SUFFIXES, TIFF_SUFFIXES,
                      existing_file, suffix_of)
from .pfm import read_pfm, read_pfm_header
from .png import png_header, read_cv2_image, read_kitti_png
from .tiff import ImageInfo, parse_nodata_text, read_tiff_with_tags, tiff_info

DISPARITY_NPZ_KEY = "disp"


def read_numpy(path) -> np.ndarray:
    """``.npy``, or ``.npz`` holding a ``disp`` array or exactly one array."""
    p = existing_file(path)
    try:
        if p.suffix.lower() == ".npy":
            return np.load(p, allow_pickle=False)
        with np.load(p, allow_pickle=False) as npz:
            keys = list(npz.keys())
            if DISPARITY_NPZ_KEY in keys:
                return npz[DISPARITY_NPZ_KEY]
            if len(keys) == 1:
                return npz[keys[0]]
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise RsadaptError(f"cannot read {p}: {' '.join(str(exc).split())}") from exc
    raise RsadaptError(f"{p} holds arrays {keys}: expected a {DISPARITY_NPZ_KEY!r} key or a single array")


def _hwc(a: np.ndarray, path) -> np.ndarray:
    if a.ndim == 2:
        return a[:, :, None]
    if a.ndim == 3:
        return a
    raise RsadaptError(f"{path}: expected an H×W or H×W×C array, got shape {a.shape}")


def read_image(path, engine: str = "auto") -> np.ndarray:
    """Any supported file as an H×W×C array in its stored dtype (PNG/JPEG channels in RGB order).

    TIFFs are decoded by tifffile or GDAL (``engine="auto"`` picks the faster, see :mod:`rsadapt.io.tiff`);
    JPEG2000, NITF, VRT, IMG and TIL files by GDAL."""
    suffix = suffix_of(path)
    if suffix in TIFF_SUFFIXES:
        return read_tiff_with_tags(path, engine)[0]
    if suffix in GDAL_SUFFIXES:
        from .gdal import read_gdal

        return read_gdal(path)[0]
    if suffix in PNG_SUFFIXES + JPEG_SUFFIXES:
        return read_cv2_image(path)
    if suffix in PFM_SUFFIXES:
        return _hwc(read_pfm(path), path)
    return _hwc(read_numpy(path), path)


def image_info(path) -> ImageInfo:
    """Size, bands, dtype and bit depth; from the header for TIFF, PNG, PFM and NPY/NPZ."""
    suffix = suffix_of(path)
    if suffix in TIFF_SUFFIXES:
        return tiff_info(path)
    if suffix in GDAL_SUFFIXES:
        from .gdal import gdal_info

        return gdal_info(path)
    if suffix in PNG_SUFFIXES:
        h, w, c, bits = png_header(path)
        return ImageInfo(h, w, c, "uint16" if bits == 16 else "uint8", bits, format="png")
    if suffix in PFM_SUFFIXES:
        p = existing_file(path)
        with open(p, "rb") as fh:
            h, w, c, _ = read_pfm_header(fh, p)
        return ImageInfo(h, w, c, "float32", 32, format="pfm")
    if suffix in NUMPY_SUFFIXES:
        a = _hwc(read_numpy(path), path)  # npz members are compressed: a header read would not save much
    else:
        a = read_cv2_image(path)
    return ImageInfo(a.shape[0], a.shape[1], a.shape[2], str(a.dtype), a.dtype.itemsize * 8,
                     format=suffix.lstrip("."))


def _single_band(a: np.ndarray, path) -> np.ndarray:
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    elif a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise RsadaptError(f"disparity file {path} must hold one band, got shape {a.shape}")
    return a


def read_disparity(path, nodata: float | None = None) -> np.ndarray:
    """Float32 H×W disparity with NaN wherever it is invalid.

    Invalid = non-finite (NaN, ±inf) or equal to ``nodata``. With ``nodata=None`` a TIFF's GDAL_NODATA
    tag (or a GDAL format's nodata) is used when present. KITTI 16-bit PNGs are decoded as value/256 with 0 = nodata; an 8-bit PNG
    is refused (its scale is unknown).
    """
    suffix = suffix_of(path, what="disparity")
    tag_nodata = None
    if suffix in TIFF_SUFFIXES:
        arr, georef = read_tiff_with_tags(path)
        tag_nodata = parse_nodata_text(georef.get("GDAL_NODATA"), str(path))
    elif suffix in GDAL_SUFFIXES:
        from .gdal import read_gdal

        arr, tag_nodata = read_gdal(path, "disparity")
    elif suffix in PNG_SUFFIXES:
        if png_header(path)[3] != 16:
            raise RsadaptError(f"disparity PNG {path} is not 16-bit: only KITTI 16-bit PNGs (value/256) are supported")
        arr = read_kitti_png(path)
    elif suffix in PFM_SUFFIXES:
        arr = read_pfm(path)
    elif suffix in NUMPY_SUFFIXES:
        arr = read_numpy(path)
    else:
        raise RsadaptError(f"unsupported disparity extension {suffix!r} for {path} (JPEG cannot hold disparity)")
    disp = _single_band(np.asarray(arr), path).astype(np.float32, copy=True)
    if nodata is None:
        nodata = tag_nodata
    invalid = ~np.isfinite(disp)
    if nodata is not None and math.isfinite(float(nodata)):
        invalid |= disp == np.float32(nodata)
    disp[invalid] = np.nan
    return disp
