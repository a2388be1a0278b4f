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

from .utils import make_temp_beside

from .errors import RsadaptError
from .predict import (DEFAULT_OVERLAP, DEFAULT_TILE, OUTPUT_NODATA, TiledPredictor, _row_bands, data_mask)

_WRITE_TILE = 256


class _MemmapAccumulator:
    """Weighted sums of each view and the shared weight sum, on disk; tiles must arrive row by row."""

    def __init__(self, folder: Path, height: int, width: int, views: tuple[str, ...]) -> None:
        self.height, self.width = height, width
        self.paths: dict[str, str] = {}
        for name in (*views, "weights"):
            fd, path = tempfile.mkstemp(prefix=f".rsadapt-{name}-", suffix=".f32", dir=folder)
            os.close(fd)
            with open(path, "r+b") as fh:  # sparse, zero-filled file of the full size
                fh.truncate(height * width * 4)
            self.paths[name] = path
        self._band: tuple[int, int] | None = None
        self._maps: dict[str, np.memmap] = {}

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


def _write_tiled_tiff(path: Path, tiles: Iterator[np.ndarray], height: int, width: int, georef: dict) -> None:
    import tifffile

    from .io.tiff import georef_extratags

    georef = {k: v for k, v in (georef or {}).items() if k != "GDAL_NODATA"}
    fd, tmp = make_temp_beside(path)
    os.close(fd)
    try:
        tifffile.imwrite(tmp, tiles, shape=(height, width), dtype=np.float32, tile=(_WRITE_TILE, _WRITE_TILE),
                         photometric="minisblack", compression="zlib",
                         extratags=georef_extratags(georef, nodata=OUTPUT_NODATA))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if right_out is not None:
        right_out = Path(right_out)
        right_out.parent.mkdir(parents=True, exist_ok=True)
    left_nodata = nodata if nodata is not None else image_info(left_path).nodata
    right_nodata = nodata if nodata is not None else image_info(right_path).nodata
    tiler = TiledPredictor(model, tile=tile, overlap=overlap, ramp=ramp, device=device, progress=progress)
    start = time.perf_counter()
    with open_raster(left_path) as left, open_raster(right_path) as right:
        h, w = left.shape[:2]
        if tuple(right.shape[:2]) != (h, w):
            raise RsadaptError(f"left image {left_path} is {h}x{w} but right image {right_path} is "
                               f"{right.shape[0]}x{right.shape[1]}")
        views = ("left", "right") if right_out is not None else ("left",)
        acc = _MemmapAccumulator(out_path.parent, h, w, views)
        try:
            tiler.run(left, right, accumulate=acc, want_right=right_out is not None, left_nodata=left_nodata,
                      right_nodata=right_nodata)
            acc.finish()
            _write_tiled_tiff(out_path, _output_tiles(acc, "left", left, left_nodata), h, w, _georef_of(left_path))
            if right_out is not None:
                _write_tiled_tiff(right_out, _output_tiles(acc, "right", right, right_nodata), h, w,
                                  _georef_of(right_path))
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
    results = []
    for left, right in batch_pairs(spec):
        out = out_dir / f"{left.stem}_disp.tif"
        right_out = out_dir / f"{left.stem}_disp_right.tif" if right_view else None
        results.append(predict_scene(model, left, right, out, right_out=right_out, **kwargs))
    return results
