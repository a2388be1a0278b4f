"""TIFF / GeoTIFF: images as H×W×C in their native dtype, float32 disparity with a nodata tag, and the GeoTIFF
tags (georeference, RPCs, GDAL metadata) carried from an input to an output.

Two engines share the work. tifffile parses every header (the size checks below run before a pixel is
decoded) and decodes uncompressed images, which it memory-maps faster than GDAL reads them; GDAL (rasterio)
decodes compressed and bit-packed single-image TIFFs (2-3x faster than tifffile for deflate, and the only one
of the two here with LZW, ZSTD, JPEG, LERC and 11/12-bit packing) and writes every GeoTIFF: tiled, deflate,
cloud-optimized on request. ``benchmarks/bench_io.py`` measures both.
"""
from __future__ import annotations

import io as _bytesio
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from ..errors import RsadaptError
from ..utils import atomic_write_bytes, check_whole_read
from ._common import existing_file, output_path
from .tags import (GDAL_NODATA, GEO_TAGS, ImageInfo, format_nodata, georef_extratags,  # noqa: F401  (public here)
                   georef_of_page)

def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# Most bytes one stored byte can decode to, per TIFF compression code: none (exact), LZW (its 12-bit
# table is reset every 4094 codes), deflate (1032:1 at best), PackBits (128 bytes from 2). Other codecs
# (zstd, LZMA, JPEG...) are bounded by the memory limit only.
_MAX_RATIO = {1: 1, 5: 2100, 8: 1100, 32946: 1100, 32773: 64}
_MAX_SERIES_PAGES_CHECKED = 100_000


def check_tiff_sizes(tif, path, *, whole: bool = True) -> None:
    """Compare what the header declares with what the file holds, before anything is allocated: every
    strip / tile must lie inside the file, uncompressed data must be as large as the declared image,
    compressed data cannot decode to more than its codec allows, and (``whole``) the decoded image must
    fit in memory. A tiny file that declares a huge image is refused with a line naming both sizes."""
    size = int(tif.filehandle.size)
    series = tif.series[0]
    dtype = np.dtype(series.dtype)
    shape = tuple(int(v) for v in series.shape)
    declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
    dims = "x".join(str(v) for v in shape)
    if declared == 0:
        raise RsadaptError(f"cannot read TIFF {path}: it declares an empty {dims} image")
    stored = 0
    for i, page in enumerate(series.pages):
        if i >= _MAX_SERIES_PAGES_CHECKED or page is None:
            break
        offsets, counts = page.dataoffsets, page.databytecounts
        if len(offsets) != len(counts) or not len(offsets):
            raise RsadaptError(f"cannot read TIFF {path}: it declares a {dims} image but page {i} has no (or mismatched) strip "
                               f"offsets and byte counts")
        for off, count in zip(offsets, counts):
            if off + count > size:
                raise RsadaptError(f"cannot read TIFF {path}: it declares a {dims} image whose data ends at byte {off + count}, "
                                   f"beyond the end of the {size}-byte file (truncated or corrupt header)")
        stored += int(sum(int(c) for c in counts))
        compression = int(getattr(page, "compression", 1))
        page_bytes = int(np.prod([int(v) for v in page.shape], dtype=object)) * dtype.itemsize
        ratio = _MAX_RATIO.get(compression)
        if compression == 1 and int(sum(int(c) for c in counts)) < page_bytes and \
                getattr(page, "bitspersample", 8) not in (1, 2, 4):
            raise RsadaptError(f"cannot read TIFF {path}: it declares a {dims} image ({page_bytes} bytes uncompressed) but holds "
                               f"only {int(sum(int(c) for c in counts))} bytes of pixel data")
        if ratio is not None and compression != 1 and page_bytes > ratio * int(sum(int(c) for c in counts)) + 65536:
            raise RsadaptError(f"cannot read TIFF {path}: it declares a {dims} image ({page_bytes} bytes) that its "
                               f"{int(sum(int(c) for c in counts))} bytes of compressed data cannot hold")
    if whole:
        check_whole_read(path, shape, dtype.itemsize, "TIFF ")


@contextmanager
def tifffile_messages(path):
    """Hold tifffile's log lines while a file is read: dropped when the read fails (the error names the
    problem), passed on as one-line warnings naming the file when it succeeds."""
    import logging
    import warnings

    records: list[str] = []

    class _Collect(logging.Handler):
        def emit(self, record) -> None:
            records.append(" ".join(record.getMessage().split()))

    logger = logging.getLogger("tifffile")
    saved = logger.handlers[:], logger.propagate
    logger.handlers, logger.propagate = [_Collect(level=logging.WARNING)], False
    try:
        yield
    finally:
        logger.handlers, logger.propagate = saved
    for message in dict.fromkeys(records):
        warnings.warn(f"TIFF {path}: {message}", RuntimeWarning, stacklevel=3)


@contextmanager
def open_tiff(path, *, whole: bool = True):
    """``tifffile.TiffFile`` whose every failure (truncated, corrupt, not a TIFF, a header declaring more
    than the file holds) is an RsadaptError naming the file."""
    p = existing_file(path)
    with tifffile_messages(p), _open_tiff(p, whole=whole) as tif:
        yield tif


@contextmanager
def _open_tiff(p, *, whole: bool):
    try:
        tif = tifffile.TiffFile(p)
    except Exception as exc:  # tifffile raises TiffFileError, ValueError, struct.error, OSError...
        raise RsadaptError(f"cannot read TIFF {p}: {_one_line(exc)}") from exc
    try:
        if not tif.series:
            raise RsadaptError(f"TIFF {p} holds no image")
        check_tiff_sizes(tif, p, whole=whole)
        yield tif
    except RsadaptError:
        raise
    except Exception as exc:  # decoding errors: zlib.error on a truncated strip, short reads...
        raise RsadaptError(f"cannot read TIFF {p}: {_one_line(exc)}") from exc
    finally:
        tif.close()


def hwc_order(axes: str) -> tuple[int, int, list[int]]:
    """Positions of Y, X and the remaining (band-like) axes in a tifffile series' ``axes`` string."""
    if "Y" not in axes or "X" not in axes:
        raise RsadaptError(f"TIFF series with axes {axes!r} has no Y/X plane")
    yi, xi = axes.index("Y"), axes.index("X")
    return yi, xi, [i for i in range(len(axes)) if i not in (yi, xi)]


def to_hwc(arr: np.ndarray, axes: str) -> np.ndarray:
    """Any tifffile layout (YXS contig, SYX planar, QYX one page per band…) as H×W×C."""
    yi, xi, rest = hwc_order(axes)
    arr = np.transpose(arr, [yi, xi, *rest])
    return arr.reshape(arr.shape[0], arr.shape[1], -1)


def parse_nodata_text(text, where: str) -> float | None:
    """A GDAL_NODATA string as a float (``"-999"``, ``"nan"``, ``"inf"``)."""
    if text is None:
        return None
    try:
        return float(str(text).strip())
    except ValueError:
        raise RsadaptError(f"GDAL_NODATA tag {text!r} of {where} is not a number") from None


ENGINES = ("auto", "tifffile", "rasterio")


def check_engine(engine: str) -> str:
    if engine not in ENGINES:
        raise RsadaptError(f"unknown raster engine {engine!r} (one of {', '.join(ENGINES)})")
    return engine


def gdal_decodes(series, engine: str = "auto") -> bool:
    """Whether GDAL rather than tifffile should decode ``series``: ``auto`` picks GDAL for a single-image
    series that is compressed or bit-packed (11/12-bit); a multi-page series (one band per page) stays
    with tifffile, which stacks its pages."""
    if check_engine(engine) != "auto":
        return engine == "rasterio" and len(series.pages) == 1
    if len(series.pages) != 1 or getattr(series.pages[0], "imagedepth", 1) != 1:
        return False
    page = series.pages[0]
    bits = page.bitspersample
    bits = max(bits) if isinstance(bits, tuple) else bits
    return int(getattr(page, "compression", 1)) != 1 or int(bits) not in (8, 16, 32, 64)


def gdal_series_layout(ds, series, path):
    """``(shape, dtype)`` of the dataset GDAL opened when it matches tifffile's reading of the series
    (the same H×W×C and dtype), else ``None`` (tifffile then decodes it)."""
    from .gdal import dataset_layout

    yi, xi, rest = hwc_order(series.axes)
    want = (int(series.shape[yi]), int(series.shape[xi]), int(np.prod([series.shape[i] for i in rest])) if rest else 1)
    try:
        shape, dtype = dataset_layout(ds, path)
    except RsadaptError:
        return None
    return (shape, dtype) if shape == want and dtype == np.dtype(series.dtype) else None


def _decode(tif, path, engine: str) -> np.ndarray:
    series = tif.series[0]
    if gdal_decodes(series, engine):
        from .gdal import read_window
        from .gdal_open import open_dataset_or_none

        with open_dataset_or_none(path, "TIFF") as ds:
            layout = gdal_series_layout(ds, series, path) if ds is not None else None
            if layout is not None:
                return read_window(ds, 0, layout[0][0], 0, layout[0][1], *layout)
        if engine == "rasterio":
            raise RsadaptError(f"cannot read TIFF {path} with GDAL: it does not see the image tifffile sees")
    return to_hwc(series.asarray(), series.axes)  # multi-page series, or a TIFF GDAL reads differently


def read_tiff(path, engine: str = "auto") -> np.ndarray:
    """The first image of a TIFF as H×W×C in its stored dtype (8/11/12/16-bit, float32…; contig or planar)."""
    return read_tiff_with_tags(path, engine)[0]


def read_tiff_with_tags(path, engine: str = "auto") -> tuple[np.ndarray, dict[str, Any]]:
    """``(H×W×C array, georef dict)``; the header is parsed (and checked) once by tifffile, the pixels are
    decoded by the engine :func:`gdal_decodes` picks (``engine="tifffile"`` / ``"rasterio"`` forces one)."""
    check_engine(engine)
    with open_tiff(path) as tif:
        return _decode(tif, existing_file(path), engine), georef_of_page(tif.pages[0])


def tiff_info(path) -> ImageInfo:
    """Header-only description of a TIFF (no pixel is decoded)."""
    with open_tiff(path, whole=False) as tif:
        series = tif.series[0]
        yi, xi, rest = hwc_order(series.axes)
        shape = series.shape
        bands = int(np.prod([shape[i] for i in rest])) if rest else 1
        page = tif.pages[0]
        bits = page.bitspersample
        georef = georef_of_page(page)
        return ImageInfo(height=int(shape[yi]), width=int(shape[xi]), bands=bands, dtype=str(series.dtype),
                         bit_depth=int(max(bits) if isinstance(bits, tuple) else bits), georef=georef,
                         nodata=parse_nodata_text(georef.get("GDAL_NODATA"), str(path)), format="tiff")


# GDAL reads georeference from files beside a TIFF too (WorldView's .RPB, ESRI world files, PAM .aux.xml).
_SIDECARS = (".RPB", ".rpb", "_RPC.TXT", "_rpc.txt", ".tfw", ".TFW", ".tifw", ".wld", ".aux.xml")
_TAG_GROUPS = {"geo": ("ModelPixelScale", "ModelTiepoint", "ModelTransformation", "GeoKeyDirectory",
                       "GeoDoubleParams", "GeoAsciiParams"),
               "rpc": ("RPCCoefficient",), "metadata": ("GDAL_METADATA",), "nodata": ("GDAL_NODATA",)}


def _sidecars(p) -> bool:
    p = Path(p)
    names = [p.with_suffix(s) for s in _SIDECARS[:2] + _SIDECARS[4:8]] + \
        [p.with_name(p.stem + s) for s in _SIDECARS[2:4]] + [p.with_name(p.name + ".aux.xml")]
    return any(n.is_file() for n in names)


def read_georef(path) -> dict[str, Any]:
    """The GeoTIFF tags (names of :data:`GEO_TAGS`) describing ``path`` on Earth; ``{}`` when it has none.

    A TIFF's own tags are returned as stored (read by tifffile); what GDAL finds in a sidecar (``.RPB``,
    ``_RPC.TXT``, world file, ``.aux.xml``) fills the groups the file lacks. For JPEG2000, NITF, VRT and the
    other GDAL formats the tags are those GDAL writes for the dataset: CRS, transform or GCPs, RPCs
    (RPCCoefficient, tag 50844), dataset metadata (GDAL_METADATA, 42112) and nodata (GDAL_NODATA)."""
    from ._common import GDAL_SUFFIXES, suffix_of

    suffix = Path(path).suffix.lower()
    if suffix in GDAL_SUFFIXES:
        from .gdal_georef import read_dataset_georef

        return read_dataset_georef(path)
    if suffix not in (".tif", ".tiff"):
        suffix_of(path)  # an unsupported extension is an error; PNG/PFM/NPZ carry no georeference
        existing_file(path)
        return {}
    with open_tiff(path, whole=False) as tif:
        georef = georef_of_page(tif.pages[0])
    if _sidecars(path):
        from .gdal_georef import read_dataset_georef

        seen = read_dataset_georef(path)
        for names in _TAG_GROUPS.values():
            if not any(n in georef for n in names):
                georef.update({n: seen[n] for n in names if n in seen})
    return georef


def _write(path, data: np.ndarray, **kwargs) -> None:
    buf = _bytesio.BytesIO()
    tifffile.imwrite(buf, data, **kwargs)
    atomic_write_bytes(output_path(path), buf.getvalue())


def write_tiff(path, image: np.ndarray, *, georef: dict | None = None, compression: str | None = "adobe_deflate",
               planar: bool = False, nodata: float | None = None, tile: int = 256, cog: bool = False) -> None:
    """Write an H×W or H×W×C image in its dtype as a tiled GeoTIFF (bands interleaved, or one plane each
    with ``planar``; a cloud-optimized GeoTIFF with overviews when ``cog``), carrying ``georef`` (a tag dict
    from :func:`read_georef`: CRS, transform, RPCs, metadata) and ``nodata``. Types GDAL cannot store in a
    GeoTIFF (float16, bool) are written by tifffile, in strips."""
    from .gdal import GDAL_DTYPES, write_geotiff

    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3:
        raise RsadaptError(f"write_tiff({path}): expected H×W or H×W×C, got shape {img.shape}")
    if img.dtype.name in GDAL_DTYPES:
        write_geotiff(path, img, georef={k: v for k, v in (georef or {}).items() if k not in ("GDAL_NODATA", GDAL_NODATA)},
                      nodata=nodata, tile=tile, compression=compression, planar=planar, cog=cog)
        return
    if cog:
        raise RsadaptError(f"write_tiff({path}): a cloud-optimized GeoTIFF cannot hold {img.dtype.name} data")
    # Compression 8 ("Adobe deflate") is the deflate code GDAL and libtiff write; tifffile's "deflate" is 32946.
    if isinstance(compression, str) and compression.lower() in ("deflate", "zlib"):
        compression = "adobe_deflate"
    photometric = "rgb" if img.shape[2] == 3 and img.dtype == np.uint8 else "minisblack"
    data = np.ascontiguousarray(np.moveaxis(img, 2, 0)) if planar else img
    if img.shape[2] == 1:
        data, planar = img[:, :, 0], False
    georef = dict(georef or {})
    if nodata is not None:
        georef["GDAL_NODATA"] = format_nodata(nodata)
    _write(path, data, photometric=photometric, compression=compression,
           planarconfig=("separate" if planar else ("contig" if img.shape[2] > 1 else None)),
           extratags=georef_extratags(georef))


def write_disparity_tiff(path, disp, nodata: float = -999.0, georef: dict | None = None, *, cog: bool = False,
                         tile: int = 256, compression: str | None = "deflate") -> None:
    """Float32 tiled deflate GeoTIFF of an H×W disparity; non-finite values are written as ``nodata``, which
    is also stored in the GDAL_NODATA tag (42113). ``georef`` (e.g. :func:`read_georef` of the left image,
    any GDAL format) is carried over: CRS, transform or GCPs, RPCs and dataset metadata. ``cog`` writes a
    cloud-optimized GeoTIFF (overviews, tiles in COG order)."""
    if type(disp).__module__.startswith("torch"):
        disp = disp.detach().cpu().numpy()
    d = np.asarray(disp, dtype=np.float32)
    squeezed = d.reshape([s for s in d.shape if s != 1]) if d.ndim > 2 else d
    if squeezed.ndim != 2:
        raise RsadaptError(f"write_disparity_tiff({path}): expected an H×W disparity, got shape {d.shape}")
    d = squeezed
    if nodata is None:
        nodata = float("nan")
    d = np.where(np.isfinite(d), d, np.float32(nodata)).astype(np.float32)
    from .gdal import write_geotiff

    georef = {k: v for k, v in (georef or {}).items() if k not in ("GDAL_NODATA", GDAL_NODATA)}
    write_geotiff(path, d, georef=georef, nodata=float(nodata), tile=tile, compression=compression, cog=cog)
