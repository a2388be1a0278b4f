"""Windowed reading of scenes too large to load whole.

Four strategies, picked per file (``Raster.mode``): an uncompressed contiguous TIFF is memory-mapped
(``memmap``: a window touches only its own bytes); a compressed or bit-packed single-image TIFF and every
GDAL format (JPEG2000, NITF, VRT...) are read window by window by GDAL (``gdal``: only the blocks the window
overlaps are decoded, JPEG2000 by its own tiles); with ``engine="tifffile"`` (or when GDAL cannot open a
TIFF) tifffile decodes the overlapped strips / tiles itself (``segments``); anything else (multi-page
compressed series, PNG/PFM/NPZ) is read whole once and sliced (``whole``).
"""
from __future__ import annotations

import threading

import numpy as np
import tifffile

from ..errors import RsadaptError
from ._common import GDAL_SUFFIXES, TIFF_SUFFIXES, existing_file, suffix_of
from .formats import read_image
from .tiff import (_one_line, check_engine, check_tiff_sizes, gdal_decodes, gdal_series_layout, hwc_order,
                   tifffile_messages, to_hwc)


class Raster:
    """A lazily read H×W×C image; use :func:`open_raster`. ``mode`` is ``memmap``, ``gdal``, ``segments`` or
    ``whole``. ``read_window`` may be called from several threads."""

    def __init__(self, path, engine: str = "auto"):
        self.path = existing_file(path)
        self.engine = check_engine(engine)
        self._tif = None
        self._memmap = None
        self._whole = None
        self._page = None
        self._ds = None
        self._lock = threading.Lock()
        suffix = suffix_of(self.path)
        if suffix in TIFF_SUFFIXES:
            self._open_tiff()
        elif suffix in GDAL_SUFFIXES:
            self._open_gdal()
        else:
            self._whole = read_image(self.path)
            self.mode = "whole"
            self.shape = self._whole.shape
            self.dtype = self._whole.dtype

    def _open_gdal(self, series=None) -> bool:
        """Open the file with GDAL (``mode == "gdal"``); with a tifffile ``series``, only when GDAL sees the
        same image (else False and tifffile reads it)."""
        from .gdal import _one_line as gdal_reason
        from .gdal import _quiet, dataset_layout

        with _quiet() as rasterio:
            try:
                ds = rasterio.open(self.path)
            except Exception as exc:  # noqa: BLE001
                if series is not None:
                    return False
                raise RsadaptError(f"cannot read image {self.path}: {gdal_reason(exc)}") from None
        try:
            if series is not None:
                layout = gdal_series_layout(ds, series, self.path)
                if layout is None:
                    ds.close()
                    return False
                self.shape, self.dtype = layout
            else:
                self.shape, self.dtype = dataset_layout(ds, self.path)
        except BaseException:
            ds.close()
            raise
        self._ds = ds
        self.mode = "gdal"
        return True

    def _open_tiff(self) -> None:
        with tifffile_messages(self.path):
            self._open_tiff_file()

    def _open_tiff_file(self) -> None:
        try:
            self._tif = tifffile.TiffFile(self.path)
            series = self._tif.series[0]
        except Exception as exc:
            if self._tif is not None:
                self._tif.close()
            raise RsadaptError(f"cannot read TIFF {self.path}: {_one_line(exc)}") from exc
        try:
            self._open_series(series)
        except BaseException:
            self.close()
            raise

    def _open_series(self, series) -> None:
        # the header must agree with the file before a window is mapped or decoded; a series read whole
        # (multi-page compressed) must also fit in memory
        windowed = series.dataoffset is not None or (len(series.pages) == 1 and
                                                     getattr(series.pages[0], "imagedepth", 1) == 1)
        self._guarded(lambda: check_tiff_sizes(self._tif, self.path, whole=not windowed))
        self._axes = series.axes
        yi, xi, rest = hwc_order(series.axes)
        self.shape = (series.shape[yi], series.shape[xi], int(np.prod([series.shape[i] for i in rest])) if rest else 1)
        self.dtype = np.dtype(series.dtype)
        page = series.pages[0] if len(series.pages) == 1 else None
        if self.engine == "rasterio" or (self.engine == "auto" and series.dataoffset is None and
                                         gdal_decodes(series, "auto")):
            if gdal_decodes(series, self.engine) and self._open_gdal(series):
                return
            if self.engine == "rasterio":
                raise RsadaptError(f"cannot read TIFF {self.path} with GDAL: it does not see the image tifffile sees")
        if series.dataoffset is not None:  # uncompressed and contiguous on disk
            self._memmap = tifffile.memmap(self.path, series=0, mode="r")
            self.mode = "memmap"
        elif page is not None and getattr(page, "imagedepth", 1) == 1:
            self._page = page
            self.mode = "segments"
        else:
            self._whole = self._guarded(lambda: to_hwc(series.asarray(), series.axes))
            self.mode = "whole"

    def _guarded(self, fn):
        try:
            return fn()
        except RsadaptError:
            raise
        except Exception as exc:  # truncated strip, corrupt deflate stream...
            raise RsadaptError(f"cannot read TIFF {self.path}: {_one_line(exc)}") from exc

    def read_window(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Rows ``[y0, y1)`` and columns ``[x0, x1)`` as an (y1−y0)×(x1−x0)×C array in the stored dtype."""
        h, w = self.shape[:2]
        if not (0 <= y0 < y1 <= h and 0 <= x0 < x1 <= w):
            raise RsadaptError(f"window rows [{y0}, {y1}) cols [{x0}, {x1}) outside {self.path} of size {h}x{w}")
        if self._whole is not None:
            return self._whole[y0:y1, x0:x1].copy()
        if self._ds is not None:
            from .gdal import _one_line as gdal_reason
            from .gdal import read_window

            with self._lock:
                try:
                    return read_window(self._ds, y0, y1, x0, x1, self.shape, self.dtype)
                except Exception as exc:  # noqa: BLE001 - a corrupt block: GDAL's own reason, not rasterio's wrapper
                    raise RsadaptError(f"cannot read {self.path}: {gdal_reason(exc)}") from None
        if self._memmap is not None:
            yi, xi, _ = hwc_order(self._axes)
            index = [slice(None)] * self._memmap.ndim
            index[yi], index[xi] = slice(y0, y1), slice(x0, x1)
            return np.ascontiguousarray(to_hwc(self._guarded(lambda: self._memmap[tuple(index)]), self._axes))
        with self._lock:
            return self._guarded(lambda: self._read_segments(y0, y1, x0, x1))

    def _read_segments(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        page = self._page
        out = np.empty((y1 - y0, x1 - x0, self.shape[2]), dtype=self.dtype)
        planar = page.planarconfig == 2 and self.shape[2] > 1
        planes = self.shape[2] if planar else 1
        per_plane = len(page.dataoffsets) // planes
        if page.is_tiled:
            seg_h, seg_w = page.tilelength, page.tilewidth
        else:
            seg_h, seg_w = page.rowsperstrip, self.shape[1]
        seg_h = min(seg_h, self.shape[0])
        n_cols = -(-self.shape[1] // seg_w)
        fh = self._tif.filehandle
        for plane in range(planes):
            for row in range(y0 // seg_h, (y1 - 1) // seg_h + 1):
                for col in range(x0 // seg_w, (x1 - 1) // seg_w + 1):
                    index = plane * per_plane + row * n_cols + col
                    fh.seek(page.dataoffsets[index])
                    raw = fh.read(page.databytecounts[index])
                    if len(raw) != page.databytecounts[index]:
                        raise RsadaptError(f"cannot read TIFF {self.path}: truncated, segment {index} is short")
                    segment = page.decode(raw, index)[0][0]  # L×W×S (edge tiles are padded)
                    sy, sx = row * seg_h, col * seg_w
                    ty0, ty1 = max(y0, sy), min(y1, sy + segment.shape[0], self.shape[0])
                    tx0, tx1 = max(x0, sx), min(x1, sx + segment.shape[1], self.shape[1])
                    block = segment[ty0 - sy:ty1 - sy, tx0 - sx:tx1 - sx]
                    target = out[ty0 - y0:ty1 - y0, tx0 - x0:tx1 - x0]
                    if planar:
                        target[..., plane] = block[..., 0]
                    else:
                        target[...] = block
        return out

    def read(self) -> np.ndarray:
        return self.read_window(0, self.shape[0], 0, self.shape[1])

    def close(self) -> None:
        self._memmap = None
        if self._ds is not None:
            self._ds.close()
            self._ds = None
        if self._tif is not None:
            self._tif.close()
            self._tif = None

    def __enter__(self) -> "Raster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Raster({str(self.path)!r}, shape={self.shape}, dtype={self.dtype}, mode={self.mode!r})"


def open_raster(path, engine: str = "auto") -> Raster:
    """A :class:`Raster` for windowed reads (``with open_raster(p) as r: r.read_window(y0, y1, x0, x1)``);
    ``engine`` (``auto``, ``tifffile``, ``rasterio``) picks who decodes a TIFF."""
    return Raster(path, engine)
