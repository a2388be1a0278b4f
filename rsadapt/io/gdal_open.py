"""Opening rasters with GDAL (through rasterio, imported lazily): one-line errors naming the file, no
NotGeoreferencedWarning for plain images, one lock around GDAL's in-memory files."""
from __future__ import annotations

import threading
import warnings
from contextlib import contextmanager

from ..errors import RsadaptError
from ._common import existing_file

_OPEN_LOCK = threading.Lock()


def _one_line(exc: BaseException) -> str:
    """One line saying why: rasterio's "See previous exception" is replaced by GDAL's own message."""
    parts, seen = [], 0
    while exc is not None and seen < 5:
        text = " ".join(str(exc).split())
        if text and "see previous exception" not in text.lower():
            parts.append(text)
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return "; ".join(dict.fromkeys(parts)) or "unreadable"


def rasterio_module():
    """rasterio, imported on first use; an RsadaptError when it is missing (it is a core dependency)."""
    try:
        import rasterio
        import rasterio.shutil  # noqa: F401 - used for COG copies
    except ImportError as exc:  # pragma: no cover - a broken install
        raise RsadaptError(f"rasterio (GDAL) is needed for this file and cannot be imported: {_one_line(exc)} "
                           f"(pip install rasterio)") from None
    return rasterio


@contextmanager
def _quiet():
    """No NotGeoreferencedWarning for plain images (most stereo pairs carry no CRS)."""
    rasterio = rasterio_module()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        yield rasterio


@contextmanager
def open_dataset(path, what: str = "raster"):
    """A rasterio dataset open for reading; every failure (missing, not a raster GDAL knows, corrupt) is a
    one-line RsadaptError naming the file."""
    p = existing_file(path)
    with _quiet() as rasterio:
        try:
            ds = rasterio.open(p)
        except Exception as exc:  # noqa: BLE001 - RasterioIOError, CPLE_* ...: the file is not readable
            raise RsadaptError(f"cannot read {what} {p}: {_one_line(exc)}") from None
        try:
            yield ds
        except RsadaptError:
            raise
        except Exception as exc:  # noqa: BLE001 - decoding errors (corrupt block, truncated codestream...)
            raise RsadaptError(f"cannot read {what} {p}: {_one_line(exc)}") from None
        finally:
            ds.close()


@contextmanager
def open_dataset_or_none(path, what: str = "raster"):
    """Like :func:`open_dataset`, but ``None`` when GDAL cannot open the file (the caller has another reader);
    failures inside the block are still RsadaptErrors naming the file."""
    p = existing_file(path)
    with _quiet() as rasterio:
        try:
            ds = rasterio.open(p)
        except Exception:  # noqa: BLE001 - not a dataset GDAL opens
            yield None
            return
        try:
            yield ds
        except RsadaptError:
            raise
        except Exception as exc:  # noqa: BLE001 - any GDAL failure while reading names the file
            raise RsadaptError(f"cannot read {what} {p}: {_one_line(exc)}") from None
        finally:
            ds.close()


def _nodata(ds) -> float | None:
    value = ds.nodatavals[0] if ds.count else None
    return None if value is None else float(value)
