"""One file in or out for the dataset code (openers, synth export, realtex), on top of :mod:`rsadapt.io`:
every failure a one-line RsadaptError naming the file."""
from __future__ import annotations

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
