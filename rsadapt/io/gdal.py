"""The GDAL engine, through rasterio: reading every raster format GDAL knows (compressed GeoTIFF, JPEG2000,
NITF, VRT, ERDAS IMG, DigitalGlobe TIL...) whole or by window, and writing tiled (optionally cloud-optimized)
GeoTIFFs that keep the CRS, geotransform / GCPs, RPCs (TIFF tag 50844) and dataset metadata (GDAL_METADATA,
tag 42112) of an input.

Georeference travels as the dict of GeoTIFF tags that :func:`rsadapt.io.read_georef` returns (names of
:data:`rsadapt.io.GEO_TAGS`); GDAL converts between that dict and its own model (CRS, transform, RPCs,
metadata) through a 1×1 GeoTIFF held in memory, so a JPEG2000 or NITF input yields the same tags GDAL would
write for it, and a tag dict read by tifffile is written back exactly as GDAL understands it.

rasterio is imported lazily: reading an uncompressed TIFF, a PNG or a PFM never loads GDAL.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RsadaptError
from ..utils import OutputError, check_whole_read
from ._common import output_path
from .gdal_georef import _apply_geo, geo_of_georef, georef_of_dataset
from .gdal_open import _nodata, _one_line, _quiet, open_dataset
from .tags import ImageInfo

# Types GDAL 3.10 stores in a GeoTIFF (no float16, no bool).
GDAL_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float32", "float64")

_COMPRESSION = {None: None, "none": None, "deflate": "DEFLATE", "adobe_deflate": "DEFLATE", "zlib": "DEFLATE",
                "lzw": "LZW", "zstd": "ZSTD", "packbits": "PACKBITS", "lzma": "LZMA", "lerc": "LERC",
                "jpeg": "JPEG", "webp": "WEBP"}
def dataset_layout(ds, path) -> tuple[tuple[int, int, int], np.dtype]:
    """``((H, W, C), dtype)`` of a dataset whose bands share one type."""
    dtypes = set(ds.dtypes)
    if len(dtypes) != 1:
        raise RsadaptError(f"raster {path} mixes band types {sorted(dtypes)}: one type for all bands is needed")
    return (int(ds.height), int(ds.width), int(ds.count)), np.dtype(ds.dtypes[0])


def read_window(ds, y0: int, y1: int, x0: int, x1: int, shape, dtype) -> np.ndarray:
    """Rows [y0, y1), cols [x0, x1) of all bands as H×W×C (GDAL writes straight into the interleaved array)."""
    from rasterio.windows import Window

    out = np.empty((y1 - y0, x1 - x0, shape[2]), dtype=dtype)
    ds.read(window=Window(x0, y0, x1 - x0, y1 - y0), out=np.moveaxis(out, 2, 0))
    return out


def read_gdal(path, what: str = "image") -> tuple[np.ndarray, float | None]:
    """``(H×W×C array in its stored dtype, nodata of band 1 or None)`` of any raster GDAL opens."""
    with open_dataset(path, what) as ds:
        shape, dtype = dataset_layout(ds, path)
        check_whole_read(path, shape, np.dtype(dtype).itemsize)
        return read_window(ds, 0, shape[0], 0, shape[1], shape, dtype), _nodata(ds)


def bit_depth_of(ds, dtype) -> int:
    """NBITS (11-bit WorldView, 12-bit Pléiades packed in 16) when GDAL knows it, else the type's width."""
    nbits = ds.tags(1, ns="IMAGE_STRUCTURE").get("NBITS") if ds.count else None
    try:
        return int(nbits) if nbits else np.dtype(dtype).itemsize * 8
    except ValueError:
        return np.dtype(dtype).itemsize * 8


def gdal_info(path):
    """:class:`rsadapt.io.ImageInfo` of any raster GDAL opens (header only)."""
    with open_dataset(path, "image") as ds:
        (h, w, c), dtype = dataset_layout(ds, path)
        return ImageInfo(height=h, width=w, bands=c, dtype=str(dtype), bit_depth=bit_depth_of(ds, dtype),
                         georef=georef_of_dataset(ds), nodata=_nodata(ds), format=str(ds.driver).lower())


# ---------------------------------------------------------------- writing

def gdal_compression(compression: str | None, path) -> str | None:
    key = compression.lower() if isinstance(compression, str) else compression
    if key not in _COMPRESSION:
        raise RsadaptError(f"unknown TIFF compression {compression!r} for {path} "
                           f"(known: {', '.join(k for k in _COMPRESSION if k)})")
    return _COMPRESSION[key]


def default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class GeoTiffWriter:
    """A tiled GeoTIFF written block by block, then put in place atomically.

    ``GeoTiffWriter(path, height, width, bands=1, dtype="float32", georef=..., nodata=..., cog=False)``;
    ``write(y0, x0, block)`` places an h×w or h×w×C block (any order; row-major tile-aligned blocks are the
    fastest); ``commit()`` finishes the file (the COG layout with overviews when ``cog``), fsyncs it and
    renames it onto ``path``; ``abort()`` removes it. As a context manager it commits on success and aborts
    on an exception, so a failed write never replaces an existing ``path``.

    ``georef`` is a GeoTIFF tag dict (:func:`rsadapt.io.read_georef` of any input, GeoTIFF, JPEG2000, NITF
    or VRT): its CRS, transform or GCPs, RPCs and dataset metadata are written the way GDAL writes them;
    ``nodata`` is stored as GDAL_NODATA. ``threads`` compress blocks in parallel (default: every CPU this
    process may use).
    """

    def __init__(self, path, height: int, width: int, bands: int = 1, dtype="float32", *,
                 georef: dict | None = None, nodata: float | None = None, tile: int = 256,
                 compression: str | None = "deflate", predictor: int | None = None, cog: bool = False,
                 planar: bool = False, photometric: str | None = None, overview_resampling: str = "nearest",
                 threads: int | None = None):
        from ..utils import make_temp_beside

        self.path = Path(path)
        dtype = np.dtype(dtype)
        if dtype.name not in GDAL_DTYPES:
            raise RsadaptError(f"cannot write {self.path}: GDAL stores no {dtype.name} GeoTIFF "
                               f"(one of {', '.join(GDAL_DTYPES)})")
        if tile <= 0 or tile % 16:
            raise RsadaptError(f"cannot write {self.path}: tile size {tile} is not a positive multiple of 16")
        if height <= 0 or width <= 0 or bands <= 0:
            raise RsadaptError(f"cannot write {self.path}: empty {height}x{width}x{bands} image")
        self.height, self.width, self.bands, self.dtype = int(height), int(width), int(bands), dtype
        self.cog, self.tile = bool(cog), int(tile)
        self._compress = gdal_compression(compression, self.path)
        self._predictor = predictor
        self._resampling = overview_resampling
        self._threads = int(threads or default_threads())
        geo = geo_of_georef(georef)
        if photometric is None:
            photometric = "RGB" if bands == 3 and dtype == np.uint8 else "MINISBLACK"
        options: dict[str, Any] = {"TILED": "YES", "BLOCKXSIZE": self.tile, "BLOCKYSIZE": self.tile,
                                   "INTERLEAVE": "BAND" if planar and bands > 1 else "PIXEL",
                                   "PHOTOMETRIC": photometric.upper(), "BIGTIFF": "IF_SAFER",
                                   "NUM_THREADS": self._threads}
        if self._compress and not self.cog:  # a COG is compressed once, by the copy into its layout
            options["COMPRESS"] = self._compress
            if predictor:
                options["PREDICTOR"] = int(predictor)
        output_path(self.path)
        try:
            fd, self._tmp = make_temp_beside(self.path)
            os.close(fd)
        except OSError as exc:
            from ..utils import output_error

            raise output_error(self.path, exc) from None
        self._final_tmp = None
        with _quiet() as rasterio:
            try:
                self._env = rasterio.Env(GDAL_PAM_ENABLED="NO")
                self._env.__enter__()
                self._ds = rasterio.open(self._tmp, "w", driver="GTiff", width=self.width, height=self.height,
                                         count=self.bands, dtype=dtype.name, nodata=nodata, **options)
                _apply_geo(self._ds, geo)
            except Exception as exc:  # noqa: BLE001 - any GDAL failure while creating names the file
                self._cleanup()
                raise OutputError(f"cannot write {self.path}: {_one_line(exc)}") from None

    def write(self, y0: int, x0: int, block) -> None:
        from rasterio.windows import Window

        b = np.asarray(block)
        if b.ndim == 2:
            b = b[:, :, None]
        h, w = b.shape[:2]
        if b.ndim != 3 or b.shape[2] != self.bands or not (0 <= y0 and y0 + h <= self.height and
                                                           0 <= x0 and x0 + w <= self.width) or not h or not w:
            raise RsadaptError(f"cannot write {self.path}: block of shape {b.shape} at row {y0}, col {x0} does not "
                               f"fit a {self.height}x{self.width}x{self.bands} image")
        try:
            self._ds.write(np.moveaxis(b.astype(self.dtype, copy=False), 2, 0), window=Window(x0, y0, w, h))
        except Exception as exc:  # noqa: BLE001 - any GDAL failure while writing names the file
            raise OutputError(f"cannot write {self.path}: {_one_line(exc)}") from None

    def commit(self) -> Path:
        try:
            self._ds.close()
            src = self._tmp
            if self.cog:
                self._final_tmp = self._tmp + ".cog"
                self._to_cog(src, self._final_tmp)
                os.unlink(src)
                src = self._final_tmp
            with open(src, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(src, self.path)
        except RsadaptError:
            self._cleanup()
            raise
        except Exception as exc:  # noqa: BLE001 - any GDAL failure while finishing names the file
            self._cleanup()
            raise OutputError(f"cannot write {self.path}: {_one_line(exc)}") from None
        self._env.__exit__(None, None, None)
        return self.path

    def _to_cog(self, src: str, dst: str) -> None:
        import rasterio.shutil

        options: dict[str, Any] = {"BLOCKSIZE": self.tile, "OVERVIEWS": "AUTO", "NUM_THREADS": self._threads,
                                   "RESAMPLING": self._resampling.upper(), "BIGTIFF": "IF_SAFER"}
        if self._compress:
            options["COMPRESS"] = self._compress
            if self._predictor:
                options["PREDICTOR"] = int(self._predictor)
        else:
            options["COMPRESS"] = "NONE"
        rasterio.shutil.copy(src, dst, driver="COG", **options)

    def abort(self) -> None:
        self._cleanup()

    def _cleanup(self) -> None:
        ds = getattr(self, "_ds", None)
        if ds is not None and not ds.closed:
            try:
                ds.close()
            except Exception:  # noqa: BLE001 - already failing
                pass
        for tmp in (getattr(self, "_tmp", None), getattr(self, "_final_tmp", None)):
            if tmp and os.path.exists(tmp):
                os.unlink(tmp)
        env = getattr(self, "_env", None)
        if env is not None:
            env.__exit__(None, None, None)
            self._env = None

    def __enter__(self) -> "GeoTiffWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_geotiff(path, data, *, shape: tuple[int, ...] | None = None, dtype=None, georef: dict | None = None,
                  nodata: float | None = None, tile: int = 256, compression: str | None = "deflate",
                  predictor: int | None = None, cog: bool = False, planar: bool = False,
                  photometric: str | None = None, threads: int | None = None) -> Path:
    """Write an H×W / H×W×C array, or an iterable of row-major tiles (``tile``×``tile`` blocks, smaller at
    the right and bottom edges; ``shape`` and ``dtype`` then required), as a tiled GeoTIFF (COG with
    ``cog=True``) carrying ``georef`` and ``nodata``; see :class:`GeoTiffWriter`."""
    if shape is None and not hasattr(data, "__next__"):
        arr = np.asarray(data)
        if arr.ndim not in (2, 3):
            raise RsadaptError(f"cannot write {path}: expected H×W or H×W×C, got shape {arr.shape}")
        h, w = arr.shape[:2]
        c = arr.shape[2] if arr.ndim == 3 else 1
        with GeoTiffWriter(path, h, w, c, arr.dtype, georef=georef, nodata=nodata, tile=tile,
                           compression=compression, predictor=predictor, cog=cog, planar=planar,
                           photometric=photometric, threads=threads) as out:
            step = max(tile, (16 << 20) // max(1, w * c * arr.dtype.itemsize) // tile * tile)  # ~16 MiB bands
            for y0 in range(0, h, step):
                out.write(y0, 0, arr[y0:y0 + step])
        return Path(path)
    if shape is None or dtype is None:
        raise RsadaptError(f"write_geotiff({path}): tiles need shape=(H, W[, C]) and dtype")
    h, w = int(shape[0]), int(shape[1])
    c = int(shape[2]) if len(shape) > 2 else 1
    tiles = iter(data)
    with GeoTiffWriter(path, h, w, c, dtype, georef=georef, nodata=nodata, tile=tile, compression=compression,
                       predictor=predictor, cog=cog, planar=planar, photometric=photometric, threads=threads) as out:
        for y0 in range(0, h, tile):
            for x0 in range(0, w, tile):
                try:
                    block = next(tiles)
                except StopIteration:
                    raise RsadaptError(f"cannot write {path}: the tiles stop at row {y0}, col {x0} of a {h}x{w} image") from None
                b = np.asarray(block)
                want = (min(tile, h - y0), min(tile, w - x0))
                if b.shape[:2] != want:
                    raise RsadaptError(f"cannot write {path}: tile at row {y0}, col {x0} has shape {b.shape}, "
                                       f"expected {want}")
                out.write(y0, x0, b)
    return Path(path)
