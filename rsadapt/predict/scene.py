"""Scene files in, GeoTIFFs out: the disparity of a whole scene (and its right view, confidence and
validity mask), tiled with bounded memory.

Memory is bounded by one row of tiles, independent of the scene height: windows are read through
:func:`rsadapt.io.open_raster`, predictions are accumulated into float32 ``numpy.memmap`` files in hidden
temp files next to the output (mapped one tile row at a time) and every output TIFF is written tile by
tile from them. Pixels where the left image holds no data (all bands 0 or the file's nodata value) are
written as nodata (−999).
"""
from __future__ import annotations

import errno
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import RsadaptError
from ..utils import OutputError, OutputSet, check_output, make_temp_beside, os_reason, output_error
from .confidence import lr_products
from .geometry import DEFAULT_TILE, PREDICT_OVERLAP, resolve_overlap, row_bands
from .lease import FolderLease, output_folders
from .tiling import OUTPUT_NODATA, TiledPredictor, count_nonfinite, data_mask, read_rows

WRITE_TILE = 256
# what each output is, in the order they are written: (dtype, nodata tag)
PRODUCTS = {"disp": (np.float32, OUTPUT_NODATA), "disp_right": (np.float32, OUTPUT_NODATA),
            "confidence": (np.float32, OUTPUT_NODATA), "validity": (np.uint8, None)}


@dataclass
class SceneOutputs:
    """The files one scene writes: ``disp`` always, the others when set."""

    disp: Path
    disp_right: Path | None = None
    confidence: Path | None = None
    validity: Path | None = None

    def items(self) -> list[tuple[str, Path]]:
        return [(name, path) for name, path in (("disp", self.disp), ("disp_right", self.disp_right),
                                                ("confidence", self.confidence), ("validity", self.validity))
                if path is not None]

    @property
    def needs_right(self) -> bool:
        """The right view is predicted for its own output and for the left-right check."""
        return any(p is not None for p in (self.disp_right, self.confidence, self.validity))

    @property
    def needs_lr(self) -> bool:
        return self.confidence is not None or self.validity is not None


_FLAGS = {"disp": "--out", "disp_right": "--right-out", "confidence": "--confidence", "validity": "--validity"}


def check_scene_outputs(left, right, outputs: SceneOutputs) -> None:
    """Refuse, before any work, an output that is an input, a folder, unwritable, or the same as another."""
    inputs = [Path(left), Path(right)]
    seen: dict[str, str] = {}
    for name, path in outputs.items():
        key = os.path.abspath(path)
        if key in seen:
            raise OutputError(f"{_FLAGS[name]} {path} is the same file as {seen[key]}")
        seen[key] = _FLAGS[name]
        check_output(path, inputs=inputs, what=_FLAGS[name])
        inputs.append(Path(path))


def _allocate(fd: int, size: int) -> None:
    """Reserve ``size`` zero bytes on disk: a memory map of a sparse file dies of SIGBUS (no message) when
    the disk fills up mid-run; reserved blocks fail here instead, with ENOSPC, before any work."""
    if size == 0:
        return
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        if exc.errno not in (getattr(errno, "EOPNOTSUPP", 95), errno.EINVAL):  # not supported here
            raise
        os.ftruncate(fd, size)
    except AttributeError:  # no posix_fallocate on this platform
        os.ftruncate(fd, size)


class MemmapAccumulator:
    """Weighted sums of each view and the shared weight sum, on disk; tiles must arrive row by row."""

    def __init__(self, folder: Path, height: int, width: int, views: tuple[str, ...]) -> None:
        self.height, self.width = height, width
        self.paths: dict[str, str] = {}
        self.received: set[str] = set()
        self._band: tuple[int, int] | None = None
        self._maps: dict[str, np.memmap] = {}
        try:
            for name in (*views, "weights"):
                fd, path = tempfile.mkstemp(prefix=f".rsadapt-{name}-", suffix=".f32", dir=folder)
                self.paths[name] = path
                try:
                    _allocate(fd, height * width * 4)
                finally:
                    os.close(fd)
        except OSError as exc:
            self.remove()
            raise OutputError(f"cannot create the {height}x{width} prediction buffers in {folder}: "
                              f"{os_reason(exc)}") from None

    def band(self, name: str, y0: int, y1: int, mode: str = "r+") -> np.memmap:
        return np.memmap(self.paths[name], dtype=np.float32, mode=mode, offset=y0 * self.width * 4,
                         shape=(y1 - y0, self.width))

    def _map_rows(self, y0: int, y1: int) -> None:
        if self._band == (y0, y1):
            return
        self._release()
        self._maps = {name: self.band(name, y0, y1) for name in self.paths}
        self._band = (y0, y1)

    def _release(self) -> None:
        for m in self._maps.values():
            m.flush()
        self._maps = {}  # unmapping drops the pages from this process's resident set
        self._band = None

    def __call__(self, view: str, y0: int, y1: int, x0: int, x1: int, weighted: np.ndarray, weights: np.ndarray):
        if view not in self.paths:
            return
        self._map_rows(y0, y1)
        self._maps[view][:, x0:x1] += weighted
        self.received.add(view)
        if view == "left":
            self._maps["weights"][:, x0:x1] += weights

    def sums(self, y0: int, y1: int) -> dict[str, np.ndarray]:
        """In-memory copies of rows ``[y0, y1)`` of every buffer that received tiles (and the weights)."""
        return {name: np.array(self.band(name, y0, y1, "r")) for name in self.paths
                if name == "weights" or name in self.received}

    def finish(self) -> None:
        self._release()

    def remove(self) -> None:
        self._release()
        for path in self.paths.values():
            if os.path.exists(path):
                os.unlink(path)


@dataclass
class ProductSpec:
    """What :func:`finish_rows` needs beyond the sums: which products, the model's range, the inputs' nodata."""

    products: tuple[str, ...]
    disp_range: tuple[int, int] | None = None
    left_nodata: float | None = None
    right_nodata: float | None = None
    lr_threshold: float = 1.0


def finish_rows(sums: dict[str, np.ndarray], left_rows: np.ndarray, right_rows: np.ndarray | None,
                spec: ProductSpec) -> dict[str, np.ndarray]:
    """The output rows of every product from the accumulated sums of those rows: disparities are
    sum / weights with −999 where no tile counted or the view holds no data; confidence and validity
    come from :func:`rsadapt.predict.confidence.lr_products`. Row-local: any banding gives the same bits.
    ``right_rows`` (the right image's rows) is needed only with a right view."""
    wts = sums["weights"]
    lr = "confidence" in spec.products or "validity" in spec.products
    wanted = {"left"} | ({"right"} if lr or "disp_right" in spec.products else set())
    left_has = data_mask(left_rows, spec.left_nodata)
    right_has = data_mask(right_rows, spec.right_nodata) if "right" in wanted else None
    out: dict[str, np.ndarray] = {}
    views = {}
    for view, has_data in (("left", left_has), ("right", right_has)):
        if view not in sums or view not in wanted:
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            d = sums[view] / wts
        bad = (wts <= 0) | ~has_data | ~np.isfinite(d)
        views[view] = np.where(bad, np.nan, d).astype(np.float32)
        d[bad] = OUTPUT_NODATA
        out["disp" if view == "left" else "disp_right"] = d.astype(np.float32, copy=False)
    if lr:
        net_conf = None
        if "confidence" in sums:
            with np.errstate(invalid="ignore", divide="ignore"):
                net_conf = sums["confidence"] / wts
        validity, confidence = lr_products(views["left"], views["right"], left_has & (wts > 0), right_has,
                                           disp_range=spec.disp_range, network_confidence=net_conf,
                                           threshold=spec.lr_threshold)
        confidence[~np.isfinite(confidence)] = OUTPUT_NODATA
        out["confidence"], out["validity"] = confidence, validity
    return {name: out[name] for name in spec.products}


def write_tiled_tiff(path: Path, tiles: Iterator[np.ndarray], height: int, width: int, georef: dict,
                     dtype=np.float32, nodata: float | None = OUTPUT_NODATA) -> str:
    """A tiled (256², deflate) GeoTIFF in a temp file beside ``path``; returns the temp name (renamed by
    the caller once every output of the command is written)."""
    import tifffile

    from ..io.tiff import georef_extratags

    georef = {k: v for k, v in (georef or {}).items() if k != "GDAL_NODATA"}
    try:
        fd, tmp = make_temp_beside(path)
    except OSError as exc:
        raise output_error(path, exc) from None
    os.close(fd)
    try:
        tifffile.imwrite(tmp, tiles, shape=(height, width), dtype=dtype, tile=(WRITE_TILE, WRITE_TILE),
                         photometric="minisblack", compression="zlib",
                         extratags=georef_extratags(georef, nodata=nodata))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, RsadaptError):
            raise output_error(path, exc) from None
        raise
    return tmp


def tiles_of(rows_of, product: str, height: int, width: int, dtype) -> Iterator[np.ndarray]:
    """Row-major 256×256 tiles of one product; ``rows_of(y0, y1, product)`` returns that product's rows
    (each output file is written in its own pass, so a pass computes and reads only what its product needs)."""
    for y0, y1 in row_bands(height, WRITE_TILE):
        rows = rows_of(y0, y1, product)
        for x0 in range(0, width, WRITE_TILE):
            yield np.ascontiguousarray(rows[:, x0:x0 + WRITE_TILE], dtype=dtype)


def georef_of(path: Path) -> dict:
    """The georeference an output carries from its input: a TIFF's tags, or for JPEG2000, NITF, VRT and the
    other GDAL formats the tags GDAL writes for them (CRS, transform or GCPs, RPCs); {} for PNG, PFM, NPZ."""
    from ..io._common import GDAL_SUFFIXES

    if Path(path).suffix.lower() not in (".tif", ".tiff") + GDAL_SUFFIXES:
        return {}
    from ..io import read_georef

    return read_georef(path)


def check_georef_pair(left_path, right_path) -> None:
    """A one-line error when both views carry a CRS and the two differ (a pair from two projections, or the
    wrong right image): the rows of the two views would not be the same ground lines."""
    from ..io.gdal import crs_of_georef

    left_crs, right_crs = crs_of_georef(georef_of(left_path)), crs_of_georef(georef_of(right_path))
    if left_crs is None or right_crs is None or left_crs == right_crs:
        return
    raise RsadaptError(f"left image {left_path} is in {_crs_name(left_crs)} but right image {right_path} is in "
                       f"{_crs_name(right_crs)}: the two views of a pair must share one CRS")


def _crs_name(crs) -> str:
    try:
        epsg = crs.to_epsg()
    except Exception:  # noqa: BLE001 - a CRS without an EPSG code
        epsg = None
    if epsg:
        return f"EPSG:{epsg}"
    text = " ".join(str(crs.to_string() if hasattr(crs, "to_string") else crs).split())
    return text if len(text) <= 80 else text[:77] + "..."


GIB = 2 ** 30


def buffer_bytes(outputs: SceneOutputs, height: int, width: int) -> int:
    """Disk the accumulators of one scene take beside its output: one float32 map per predicted view (left;
    right with a right view or the left-right check; the network confidence with the check) and the weights."""
    maps = 2 + int(outputs.needs_right) + int(outputs.needs_lr)
    return maps * int(height) * int(width) * 4


def product_bytes(outputs: SceneOutputs, height: int, width: int) -> int:
    """The outputs' pixels uncompressed (their most on disk, and the size of the band files of a run in bands)."""
    return sum(np.dtype(PRODUCTS[name][0]).itemsize for name, _ in outputs.items()) * int(height) * int(width)


def free_bytes(folder) -> int | None:
    """Free space (bytes) of the file system holding ``folder`` (or its nearest existing parent)."""
    import shutil

    folder = Path(os.path.abspath(folder))
    while not folder.exists() and folder.parent != folder:
        folder = folder.parent
    try:
        return int(shutil.disk_usage(folder).free)
    except OSError:
        return None


def _size(n: int) -> str:
    if n >= GIB / 10:
        return f"{n / GIB:.2f} GiB"
    return f"{n / 2 ** 20:.1f} MiB" if n >= 2 ** 20 else f"{n / 1024:.1f} KiB"


def check_disk_space(folder, need: int, what: str, *, then: int = 0, then_what: str = "", warn: bool = True) -> None:
    """Refuse, before any work, a scene whose temp files (``need`` bytes: the accumulators, or the band files
    of a run in bands) do not fit in the free space of ``folder``; warn (one line) when the uncompressed
    outputs written after them (``then`` bytes) may not fit either."""
    free = free_bytes(folder)
    if free is None:
        return
    if need > free:
        raise OutputError(f"not enough disk space in {folder} for {what}: {_size(need)} needed, {_size(free)} "
                          f"free; free some space or predict into another folder")
    if warn and then and need + then > free:
        print(f"rsadapt: warning: {folder} has {_size(free)} free: {what} take {_size(need)} and {then_what} up "
              f"to {_size(then)} more (uncompressed); the run may fail for lack of space", file=sys.stderr)


def check_scene_disk(outputs: SceneOutputs, height: int, width: int, left_path, *, warn: bool = True) -> None:
    """:func:`check_disk_space` of one scene predicted by :func:`predict_scene`."""
    maps = buffer_bytes(outputs, height, width) // (4 * int(height) * int(width))
    check_disk_space(outputs.disp.parent, buffer_bytes(outputs, height, width),
                     f"the prediction buffers of the {height}x{width} scene {left_path} ({maps} float32 maps)",
                     then=product_bytes(outputs, height, width), then_what="its outputs", warn=warn)


def write_products(outputs: SceneOutputs, rows_of, height: int, width: int, left_path, right_path) -> None:
    """Every output of a scene, written from ``rows_of`` and renamed into place together (or not at all)."""
    with OutputSet() as staged:
        for name, path in outputs.items():
            dtype, nodata = PRODUCTS[name]
            georef = georef_of(right_path if name == "disp_right" else left_path)
            staged.stage_temp(write_tiled_tiff(path, tiles_of(rows_of, name, height, width, dtype), height, width,
                                               georef, dtype=dtype, nodata=nodata), path)
        staged.commit()


def warn_nonfinite(path, raster) -> int:
    """Warn (one line) when a float image holds NaN / Inf pixels: they are predicted as nodata."""
    bad = count_nonfinite(raster)
    if bad:
        print(f"rsadapt: warning: {path}: {bad} NaN/Inf pixel(s) of {raster.shape[0] * raster.shape[1]} treated "
              f"as nodata", file=sys.stderr)
    return bad


def check_pair(left_path, right_path, left, right) -> tuple[int, int]:
    """The scene's size; one-line errors when the two views differ in size or band count."""
    h, w = left.shape[:2]
    if tuple(right.shape[:2]) != (h, w):
        raise RsadaptError(f"left image {left_path} is {h}x{w} but right image {right_path} is "
                           f"{right.shape[0]}x{right.shape[1]}")
    if left.shape[2] != right.shape[2]:
        raise RsadaptError(f"left image {left_path} has {left.shape[2]} band(s) but right image {right_path} "
                           f"has {right.shape[2]}")
    return h, w


def input_nodata(path, nodata: float | None) -> float | None:
    from ..io import image_info

    return nodata if nodata is not None else image_info(path).nodata


def product_spec(model, outputs: SceneOutputs, left_nodata, right_nodata, lr_threshold: float = 1.0) -> ProductSpec:
    disp_range = getattr(model, "disp_range", None)
    return ProductSpec(tuple(name for name, _ in outputs.items()),
                       tuple(int(v) for v in disp_range) if disp_range is not None else None,
                       left_nodata, right_nodata, float(lr_threshold))


def predict_scene(model, left_path, right_path, out_path, *, right_out=None, confidence_out=None, validity_out=None,
                  tile: int = DEFAULT_TILE, overlap: int | str = PREDICT_OVERLAP, ramp: str = "linear", device=None,
                  progress: bool | None = None, nodata: float | None = None,
                  lr_threshold: float = 1.0, tta=()) -> dict[str, Any]:
    """Predict the left disparity of a scene into a float32 GeoTIFF; with ``right_out`` also the right
    view, with ``confidence_out`` / ``validity_out`` the confidence map and validity bitmask
    (:mod:`rsadapt.predict.confidence`; they need the right view, predicted for them).

    The outputs carry the left image's georeference (the right output the right image's; GeoTIFF,
    JPEG2000, VRT...: CRS, transform or GCPs, RPCs; two views in different CRSs are refused), have
    nodata −999 wherever the view holds no data (all bands 0, or ``nodata`` / the file's GDAL_NODATA),
    and are computed tile by tile with bounded memory; ``overlap``: px, or ``"auto"`` (the default:
    measured on the model when the scene needs more than one tile); ``tta``: test-time steps per tile
    (:mod:`rsadapt.tta`, the left view). Before any work the free disk beside the output is checked
    against the scene's accumulators (float32 maps of the scene, :func:`buffer_bytes`). Returns a summary
    (size, tiles, seconds, Mpx/s).
    """
    with FolderLease(output_folders([out_path, right_out, confidence_out, validity_out])) as lease:
        return _predict_scene(model, left_path, right_path, out_path, right_out=right_out,
                              confidence_out=confidence_out, validity_out=validity_out, tile=tile, overlap=overlap,
                              ramp=ramp, device=device, progress=progress, nodata=nodata,
                              lr_threshold=lr_threshold, tta=tta, lease=lease)


def _predict_scene(model, left_path, right_path, out_path, *, right_out, confidence_out, validity_out, tile, overlap,
                   ramp, device, progress, nodata, lr_threshold, tta, lease) -> dict[str, Any]:
    from ..io import open_raster

    left_path, right_path = Path(left_path), Path(right_path)
    outputs = SceneOutputs(Path(out_path), *(Path(p) if p is not None else None
                                             for p in (right_out, confidence_out, validity_out)))
    check_scene_outputs(left_path, right_path, outputs)
    for folder in output_folders(p for _, p in outputs.items()):  # the ones check_scene_outputs created
        lease.add(folder)
    left_nodata, right_nodata = input_nodata(left_path, nodata), input_nodata(right_path, nodata)
    start = time.perf_counter()
    with open_raster(left_path) as left, open_raster(right_path) as right:
        h, w = check_pair(left_path, right_path, left, right)
        check_georef_pair(left_path, right_path)
        if overlap is None or overlap == "auto":
            overlap = resolve_overlap(model, tile, overlap, [(h, w)])
        tiler = TiledPredictor(model, tile=tile, overlap=overlap, ramp=ramp, device=device, progress=progress,
                               tta=tta)
        spec = product_spec(model, outputs, left_nodata, right_nodata, lr_threshold)
        check_scene_disk(outputs, h, w, left_path)
        warn_nonfinite(left_path, left)
        warn_nonfinite(right_path, right)
        views = ("left",) + (("right",) if outputs.needs_right else ()) + (("confidence",) if outputs.needs_lr else ())
        acc = MemmapAccumulator(outputs.disp.parent, h, w, views)
        try:
            tiler.run(left, right, accumulate=acc, want_right=outputs.needs_right, left_nodata=left_nodata,
                      right_nodata=right_nodata, want_confidence=outputs.needs_lr)
            acc.finish()

            def rows_of(y0, y1, product):
                needs_right = outputs.needs_right and product != "disp"
                return finish_rows(acc.sums(y0, y1), read_rows(left, y0, y1),
                                   read_rows(right, y0, y1) if needs_right else None,
                                   replace(spec, products=(product,)))[product]

            write_products(outputs, rows_of, h, w, left_path, right_path)
        finally:
            acc.remove()
    seconds = time.perf_counter() - start
    summary = {"left": str(left_path), "right": str(right_path), "out": str(outputs.disp),
               "right_out": str(outputs.disp_right) if outputs.disp_right is not None else None}
    for name in ("confidence", "validity"):
        if getattr(outputs, name) is not None:
            summary[name] = str(getattr(outputs, name))
    summary.update({"height": h, "width": w, "tiles": len(tiler.windows(h, w)), "tile": tiler.tile,
                    "overlap": tiler.overlap, "seconds": seconds,
                    "mpx_per_s": h * w / 1e6 / seconds if seconds > 0 else float("inf")})
    return summary
