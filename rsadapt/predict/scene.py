"""Scene files in, GeoTIFFs out: the disparity of a whole scene (and its right view, confidence and
validity mask: the outputs of :mod:`rsadapt.predict.outputs`), tiled with bounded memory.

Memory is bounded by one row of tiles, independent of the scene height: windows are read through
:func:`rsadapt.io.open_raster`, predictions are accumulated into float32 ``numpy.memmap`` files in hidden
temp files next to the output (mapped one tile row at a time) and every output TIFF is written tile by
tile from them. Pixels where the left image holds no data (all bands 0 or the file's nodata value) are
written as nodata (−999).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import RsadaptError
from ..utils import OutputError, OutputSet, make_temp_beside, output_error
from .accumulate import MemmapAccumulator
from .geometry import DEFAULT_TILE, PREDICT_OVERLAP, resolve_overlap, row_bands
from .lease import FolderLease, output_folders
from .outputs import Output, SceneOutputs, check_scene_outputs, finish_rows, outputs_of_keywords, row_spec
from .tiling import OUTPUT_NODATA, TiledPredictor, count_nonfinite, read_rows

WRITE_TILE = 256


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


def tiles_of(rows_of, output: Output, height: int, width: int) -> Iterator[np.ndarray]:
    """Row-major 256×256 tiles of one output; ``rows_of(y0, y1, output)`` returns that output's rows
    (each output file is written in its own pass, so a pass computes and reads only what its output needs)."""
    for y0, y1 in row_bands(height, WRITE_TILE):
        rows = rows_of(y0, y1, output)
        for x0 in range(0, width, WRITE_TILE):
            yield np.ascontiguousarray(rows[:, x0:x0 + WRITE_TILE], dtype=output.dtype)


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
    from ..io.gdal_georef import crs_of_georef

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
    maps = len(outputs.views) + 1
    return maps * int(height) * int(width) * 4


def product_bytes(outputs: SceneOutputs, height: int, width: int) -> int:
    """The outputs' pixels uncompressed (their most on disk, and the size of the band files of a run in bands)."""
    return sum(np.dtype(o.dtype).itemsize for o in outputs.outputs) * int(height) * int(width)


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
        for output in outputs.outputs:
            path = outputs.paths[output.name]
            georef = georef_of(right_path if output.georef == "right" else left_path)
            staged.stage_temp(write_tiled_tiff(path, tiles_of(rows_of, output, height, width), height, width,
                                               georef, dtype=output.dtype, nodata=output.nodata), path)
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


def predict_scene(model, left_path, right_path, out_path, *, right_out=None, confidence_out=None, validity_out=None,
                  tile: int = DEFAULT_TILE, overlap: int | str = PREDICT_OVERLAP, ramp: str = "linear", device=None,
                  progress: bool | None = None, nodata: float | None = None,
                  lr_threshold: float = 1.0, tta=(), **more_outputs) -> dict[str, Any]:
    """Predict the left disparity of a scene into a float32 GeoTIFF; with ``right_out`` also the right
    view, with ``confidence_out`` / ``validity_out`` the confidence map and validity bitmask
    (:mod:`rsadapt.predict.confidence`; they need the right view, predicted for them); ``more_outputs``:
    the paths of outputs registered beside them (:attr:`rsadapt.predict.outputs.Output.keyword`).

    The outputs carry the left image's georeference (the right output the right image's; GeoTIFF,
    JPEG2000, VRT...: CRS, transform or GCPs, RPCs; two views in different CRSs are refused), have
    nodata −999 wherever the view holds no data (all bands 0, or ``nodata`` / the file's GDAL_NODATA),
    and are computed tile by tile with bounded memory; ``overlap``: px, or ``"auto"`` (the default:
    measured on the model when the scene needs more than one tile); ``tta``: test-time steps per tile
    (:mod:`rsadapt.tta`, the left view). Before any work the free disk beside the output is checked
    against the scene's accumulators (float32 maps of the scene, :func:`buffer_bytes`). Returns a summary
    (size, tiles, seconds, Mpx/s).
    """
    outputs = outputs_of_keywords(out_path, dict(right_out=right_out, confidence_out=confidence_out,
                                                 validity_out=validity_out, **more_outputs), "predict_scene")
    with FolderLease(output_folders(p for _, p in outputs.items())) as lease:
        return _predict_scene(model, left_path, right_path, outputs, tile=tile, overlap=overlap, ramp=ramp,
                              device=device, progress=progress, nodata=nodata, lr_threshold=lr_threshold, tta=tta,
                              lease=lease)


def _predict_scene(model, left_path, right_path, outputs: SceneOutputs, *, tile, overlap, ramp, device, progress,
                   nodata, lr_threshold, tta, lease) -> dict[str, Any]:
    from ..io import open_raster

    left_path, right_path = Path(left_path), Path(right_path)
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
        spec = row_spec(model, left_nodata, right_nodata, lr_threshold)
        check_scene_disk(outputs, h, w, left_path)
        warn_nonfinite(left_path, left)
        warn_nonfinite(right_path, right)
        views = outputs.views
        acc = MemmapAccumulator(outputs.disp.parent, h, w, views)
        try:
            tiler.run(left, right, accumulate=acc, want_right="right" in views, left_nodata=left_nodata,
                      right_nodata=right_nodata, want_confidence="confidence" in views)
            acc.finish()

            def rows_of(y0, y1, output: Output):
                return finish_rows(acc.sums(y0, y1, output.views), read_rows(left, y0, y1),
                                   read_rows(right, y0, y1) if output.needs_right else None, spec,
                                   (output.name,))[output.name]

            write_products(outputs, rows_of, h, w, left_path, right_path)
        finally:
            acc.remove()
    seconds = time.perf_counter() - start
    summary = {"left": str(left_path), "right": str(right_path), **outputs.summary()}
    summary.update({"height": h, "width": w, "tiles": len(tiler.windows(h, w)), "tile": tiler.tile,
                    "overlap": tiler.overlap, "seconds": seconds,
                    "mpx_per_s": h * w / 1e6 / seconds if seconds > 0 else float("inf")})
    return summary
