"""One file in or out for the dataset code (openers, synth export, realtex), on top of :mod:`rsadapt.io`:
every failure a one-line RsadaptError naming the file."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import io as rio
from ..errors import RsadaptError


def read_raster(path) -> np.ndarray:
    """An image as H×W×C in its stored dtype (C ≥ 1)."""
    path = Path(path)
    try:
        array = rio.read_image(path)
    except RsadaptError:
        raise
    except Exception as exc:  # noqa: BLE001 - a corrupt file must still name itself in one line
        raise RsadaptError(f"cannot read {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    return array if array.ndim == 3 else array[..., None]


def declared_nodata(path) -> float | None:
    """The image nodata a file declares (a TIFF's GDAL_NODATA tag, a GDAL format's nodata), or None; read
    from the header, and only for the formats that can declare one."""
    from ..io._common import GDAL_SUFFIXES, TIFF_SUFFIXES

    if Path(path).suffix.lower() not in TIFF_SUFFIXES + GDAL_SUFFIXES:
        return None
    try:
        return rio.image_info(path).nodata
    except RsadaptError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise RsadaptError(f"cannot read {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None


def zero_declared_nodata(array: np.ndarray, nodata: float | None) -> np.ndarray:
    """H×W×C ``array`` with the pixels whose every band equals ``nodata`` set to 0 in all bands — the fill
    value every statistic (band stats, per-image z-score, masks) already leaves out; unchanged (the same
    object) when there is none."""
    if nodata is None or not math.isfinite(float(nodata)) or float(nodata) == 0.0:
        return array
    declared = np.all(array == nodata, axis=-1)
    if not declared.any():
        return array
    return np.where(declared[..., None], np.zeros((), array.dtype), array)


def read_image_data(path) -> np.ndarray:
    """:func:`read_raster` with the file's declared nodata pixels zeroed (:func:`zero_declared_nodata`):
    how the datasets read their images, so a declared nodata value never enters a statistic."""
    return zero_declared_nodata(read_raster(path), declared_nodata(path))


def read_disparity_array(path, nodata, *, encoding: str = "float") -> np.ndarray:
    """H×W float32 with NaN where invalid. ``encoding="kitti"``: uint16 PNG d×256, 0 = no data."""
    path = Path(path)
    try:
        if encoding == "kitti":
            return rio.read_kitti_png(path)
        return rio.read_disparity(path, nodata)
    except RsadaptError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise RsadaptError(f"cannot read {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None


write_tiff = rio.write_tiff
write_disparity_tiff = rio.write_disparity_tiff
write_pfm = rio.write_pfm
write_kitti_png = rio.write_kitti_png
