"""Scene files in, disparity GeoTIFFs out: the I/O half of :mod:`rsadapt.predict`.

Accumulators are float32 ``numpy.memmap`` files in a hidden temp file next to the output, mapped one
tile row at a time, so resident memory stays at about one row of tiles whatever the scene height.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import RsadaptError
from .predict import (DEFAULT_OVERLAP, DEFAULT_TILE, OUTPUT_NODATA, TiledPredictor, _row_bands, count_nonfinite,
                      data_mask)
from .utils import OutputError, OutputSet, check_output, make_temp_beside, os_reason, output_error

_WRITE_TILE = 256


def _allocate(fd: int, size: int) -> None:
    """Reserve ``size`` zero bytes on disk: a memory map of a sparse file dies of SIGBUS (no message) when
    the disk fills up mid-run; reserved blocks fail here instead, with ENOSPC, before any work."""
    if size == 0:
        return
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        if exc.errno not in (getattr(__import__("errno"), "EOPNOTSUPP", 95), 22):  # not supported here
            raise
        os.ftruncate(fd, size)
    except AttributeError:  # no posix_fallocate on this platform
        os.ftruncate(fd, size)


class _MemmapAccumulator:
    """Weighted sums of each view and the shared weight sum, on disk; tiles must arrive row by row."""

    def __init__(self, folder: Path, height: int, width: int, views: tuple[str, ...]) -> None:
        self.height, self.width = height, width
        self.paths: dict[str, str] = {}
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
        self._map_rows(y0, y1)
        self._maps[view][:, x0:x1] += weighted
        if view == "left":
            self._maps["weights"][:, x0:x1] += weights

    def finish(self) -> None:
        self._release()

    def remove(self) -> None:
        self._release()
        for path in self.paths.values():
            if os.path.exists(path):
                os.unlink(path)


def _output_tiles(acc: _MemmapAccumulator, view: str, raster, nodata_in) -> Iterator[np.ndarray]:
    """Row-major 256×256 output tiles: acc / weights, nodata where the view has no data."""
    w = acc.width
    for y0, y1 in _row_bands(acc.height, _WRITE_TILE):
        s = np.array(acc.band(view, y0, y1, "r"))
        wts = np.array(acc.band("weights", y0, y1, "r"))
        has_data = data_mask(np.asarray(raster.read_window(y0, y1, 0, w)), nodata_in)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = s / wts
        d[(wts <= 0) | ~has_data | ~np.isfinite(d)] = OUTPUT_NODATA
        for x0 in range(0, w, _WRITE_TILE):
            yield np.ascontiguousarray(d[:, x0:x0 + _WRITE_TILE], dtype=np.float32)


def _write_tiled_tiff(path: Path, tiles: Iterator[np.ndarray], height: int, width: int, georef: dict) -> str:
    """The tiled float32 GeoTIFF in a temp file beside ``path``; returns the temp name (renamed by the caller
    once every output of the command is written)."""
    import tifffile

    from .io.tiff import georef_extratags

    georef = {k: v for k, v in (georef or {}).items() if k != "GDAL_NODATA"}
    try:
        fd, tmp = make_temp_beside(path)
    except OSError as exc:
        raise output_error(path, exc) from None
    os.close(fd)
    try:
        tifffile.imwrite(tmp, tiles, shape=(height, width), dtype=np.float32, tile=(_WRITE_TILE, _WRITE_TILE),
                         photometric="minisblack", compression="zlib",
                         extratags=georef_extratags(georef, nodata=OUTPUT_NODATA))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, RsadaptError):
            raise output_error(path, exc) from None
        raise
    return tmp


def warn_nonfinite(path, raster) -> int:
    """Warn (one line) when a float image holds NaN / Inf pixels: they are predicted as nodata."""
    import sys

    bad = count_nonfinite(raster)
    if bad:
        print(f"rsadapt: warning: {path}: {bad} NaN/Inf pixel(s) of {raster.shape[0] * raster.shape[1]} treated "
              f"as nodata", file=sys.stderr)
    return bad


def _georef_of(path: Path) -> dict:
    if path.suffix.lower() not in (".tif", ".tiff"):
        return {}
    from .io import read_georef

    return read_georef(path)


def predict_scene(model, left_path, right_path, out_path, *, right_out=None, tile: int = DEFAULT_TILE,
                  overlap: int = DEFAULT_OVERLAP, ramp: str = "linear", device=None, progress: bool | None = None,
                  nodata: float | None = None) -> dict[str, Any]:
    """Predict the left (and with ``right_out`` the right-view) disparity of a scene into float32 GeoTIFFs.

    The output carries the left image's georeference tags (the right output the right image's), has
    nodata −999 wherever the view holds no data (all bands 0, or ``nodata`` / the file's GDAL_NODATA),
    and is computed tile by tile with bounded memory. Returns a summary (size, tiles, seconds, Mpx/s).
    """
    from .io import image_info, open_raster

    left_path, right_path, out_path = Path(left_path), Path(right_path), Path(out_path)
    check_output(out_path, inputs=(left_path, right_path), what="--out")
    if right_out is not None:
        right_out = Path(right_out)
        if os.path.abspath(right_out) == os.path.abspath(out_path):
            raise OutputError(f"--right-out {right_out} is the same file as --out")
        check_output(right_out, inputs=(left_path, right_path, out_path), what="--right-out")
    left_nodata = nodata if nodata is not None else image_info(left_path).nodata
    right_nodata = nodata if nodata is not None else image_info(right_path).nodata
    tiler = TiledPredictor(model, tile=tile, overlap=overlap, ramp=ramp, device=device, progress=progress)
    start = time.perf_counter()
    with open_raster(left_path) as left, open_raster(right_path) as right:
        h, w = left.shape[:2]
        if tuple(right.shape[:2]) != (h, w):
            raise RsadaptError(f"left image {left_path} is {h}x{w} but right image {right_path} is "
                               f"{right.shape[0]}x{right.shape[1]}")
        if left.shape[2] != right.shape[2]:
            raise RsadaptError(f"left image {left_path} has {left.shape[2]} band(s) but right image {right_path} "
                               f"has {right.shape[2]}")
        warn_nonfinite(left_path, left)
        warn_nonfinite(right_path, right)
        views = ("left", "right") if right_out is not None else ("left",)
        acc = _MemmapAccumulator(out_path.parent, h, w, views)
        try:
            with OutputSet() as outputs:  # both outputs appear together, after everything succeeded
                tiler.run(left, right, accumulate=acc, want_right=right_out is not None, left_nodata=left_nodata,
                          right_nodata=right_nodata)
                acc.finish()
                outputs.stage_temp(_write_tiled_tiff(out_path, _output_tiles(acc, "left", left, left_nodata), h, w,
                                                     _georef_of(left_path)), out_path)
                if right_out is not None:
                    outputs.stage_temp(_write_tiled_tiff(right_out, _output_tiles(acc, "right", right, right_nodata),
                                                         h, w, _georef_of(right_path)), right_out)
                outputs.commit()
        finally:
            acc.remove()
    seconds = time.perf_counter() - start
    return {"left": str(left_path), "right": str(right_path), "out": str(out_path),
            "right_out": str(right_out) if right_out is not None else None, "height": h, "width": w,
            "tiles": len(tiler.windows(h, w)), "tile": tiler.tile, "overlap": tiler.overlap,
            "seconds": seconds, "mpx_per_s": h * w / 1e6 / seconds if seconds > 0 else float("inf")}


# -- batch mode -----------------------------------------------------------------------------------------
def _pairs_from_folder(folder: Path) -> list[tuple[Path, Path]]:
    left_dir, right_dir = folder / "left", folder / "right"
    if not (left_dir.is_dir() and right_dir.is_dir()):
        raise RsadaptError(f"batch folder {folder} must hold left/ and right/ subfolders")
    pairs = []
    for left in sorted(p for p in left_dir.iterdir() if p.is_file() and not p.name.startswith(".")):
        candidates = [right_dir / left.name.replace("LEFT", "RIGHT").replace("left", "right"), right_dir / left.name]
        right = next((c for c in candidates if c.is_file()), None)
        if right is None:
            raise RsadaptError(f"no right image for {left} in {right_dir} (tried {candidates[0].name})")
        pairs.append((left, right))
    return pairs


def _pairs_from_list(list_file: Path) -> list[tuple[Path, Path]]:
    pairs = []
    for number, line in enumerate(list_file.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 2:
            raise RsadaptError(f"{list_file}:{number}: expected 'LEFT RIGHT', got {line!r}")
        left, right = (Path(f) if Path(f).is_absolute() else list_file.parent / f for f in fields)
        pairs.append((left, right))
    return pairs


def batch_pairs(spec: str) -> list[tuple[Path, Path]]:
    """(left, right) paths of a batch spec: a folder with left/ and right/, a text file of 'LEFT RIGHT'
    lines, or a dataset spec (``us3d:DIR``) whose records are files."""
    path = Path(spec)
    if path.is_dir():
        pairs = _pairs_from_folder(path)
    elif path.is_file():
        pairs = _pairs_from_list(path)
    elif ":" in spec:
        from .api import load_dataset

        dataset = load_dataset(spec)
        records = getattr(dataset, "records", None)
        if not records or not all(hasattr(r, "left") for r in records):
            raise RsadaptError(f"batch spec {spec!r}: predict works on image files; this dataset has none "
                               f"(generated data? write it first with `rsadapt synth --out DIR`)")
        pairs = [(Path(r.left), Path(r.right)) for r in records]
    else:
        raise RsadaptError(f"batch spec {spec!r} is neither a folder, a list file nor a dataset spec")
    if not pairs:
        raise RsadaptError(f"batch spec {spec!r} holds no pairs")
    return pairs


def predict_batch(model, spec: str, out_dir, *, right_view: bool = False, **kwargs) -> list[dict[str, Any]]:
    """:func:`predict_scene` over every pair of a batch spec; outputs ``OUT_DIR/<left stem>_disp.tif``
    (and ``_disp_right.tif``)."""
    out_dir = Path(out_dir)
    pairs = batch_pairs(spec)
    jobs, by_stem = [], {}
    for left, right in pairs:  # every name clash is refused before the first prediction
        if left.stem in by_stem:
            raise RsadaptError(f"batch spec {spec!r}: {by_stem[left.stem]} and {left} share the file stem "
                               f"{left.stem!r}, so both would be written to {out_dir / (left.stem + '_disp.tif')}; "
                               f"rename one of them")
        by_stem[left.stem] = left
        out = out_dir / f"{left.stem}_disp.tif"
        right_out = out_dir / f"{left.stem}_disp_right.tif" if right_view else None
        jobs.append((left, right, out, right_out))
    inputs = {os.path.abspath(p) for pair in pairs for p in pair}
    for _, _, out, right_out in jobs:
        for target in (out, right_out):
            if target is not None and os.path.abspath(target) in inputs:
                raise OutputError(f"--out-dir {out_dir}: output {target} is also an input; refusing to overwrite it")
    results = []
    for left, right, out, right_out in jobs:
        results.append(predict_scene(model, left, right, out, right_out=right_out, **kwargs))
    return results
