"""One scene (``predict --left/--right --out-dir``) shared by the ranks of a torchrun run
(:mod:`rsadapt.predict.distributed`), in *bands* of rows.

The scene's rows are cut into bands, one per row of tiles (band i ends where tile row i ends); a rank takes
a run of bands and predicts every tile row that touches them, in the order one process would, so each
pixel's blended sum is the same float32 sum: the merged GeoTIFFs are bit-identical to the single-process
outputs. The tile row shared by two ranks' runs is predicted by both (N − 1 extra tile rows in all). Each
band's output rows (:func:`rsadapt.predict.outputs.finish_rows`) are written to ``DIR/.parts/<scene>/``
and merged by rank 0.
"""
from __future__ import annotations

import contextlib
import os
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RsadaptError
from ..utils import OutputError, ensure_folder, os_reason, sha256_file
from .accumulate import BandSums
from .batch import SceneJob
from .distributed import Progress, RunSettings, one_line, remove_stale_temps, report_failure
from .geometry import row_bands
from .lease import FolderLease
from .ledger import Ledger, checksums, still_done
from .outputs import Output, finish_rows, row_spec
from .scene import check_disk_space, check_georef_pair, check_pair, input_nodata, product_bytes, warn_nonfinite, \
    write_products
from .tiling import TiledPredictor, _SceneNorm, _uses_image_normalization, band_sums, read_rows, stats_from_sums

PARTS_DIR = ".parts"
STATS_ROWS = 512  # rows per part of the scene statistics


def scene_bands(tile_rows: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Output rows of each band: band i is ``[end of tile row i − 1, end of tile row i)``."""
    bands, prev = [], 0
    for _, stop in tile_rows:
        bands.append((prev, stop))
        prev = stop
    return bands


def touching_rows(tile_rows: list[tuple[int, int]], band: tuple[int, int]) -> list[int]:
    """Indices of the tile rows whose window overlaps ``band``."""
    return [j for j, (a, b) in enumerate(tile_rows) if a < band[1] and b > band[0]]


def _band_item(name: str, index: int) -> str:
    return f"{name}#band{index:05d}"


def _band_file(parts: Path, index: int, output: str) -> Path:
    return parts / f"band{index:05d}.{output}.npy"


def _save_npy(path: Path, array: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            np.save(fh, np.ascontiguousarray(array))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if tmp.exists():
            tmp.unlink()
        raise OutputError(f"cannot write band file {path}: {os_reason(exc)}") from None


def run_scene_bands(model, job: SceneJob, out_dir, settings: RunSettings, ctx, config: str) -> dict[str, Any]:
    """One scene over the ranks of ``ctx`` in bands of tile rows (module docstring); rank 0 merges them into
    the scene's outputs. Returns the run's summary (rank 0; the other ranks a summary of their share)."""
    with FolderLease() as lease:  # rank 0 holds DIR while it runs: another run's clean-up leaves its files
        return _run_scene_bands(model, job, Path(out_dir), settings, ctx, config, lease)


def _run_scene_bands(model, job: SceneJob, out_dir: Path, settings: RunSettings, ctx, config: str,
                     lease: FolderLease) -> dict[str, Any]:
    ledger = Ledger(out_dir, ctx.rank)
    tiler = TiledPredictor(model, tile=settings.tile, overlap=settings.overlap, ramp=settings.ramp,
                           device=settings.device, progress=False, tta=settings.tta)
    start = time.perf_counter()
    parts = out_dir / PARTS_DIR / job.name
    merge_item = f"{job.name}#merge"

    def plan():
        from ..io import image_info

        info = image_info(job.left)
        h, w = int(info.height), int(info.width)
        check_georef_pair(job.left, job.right)
        bands = scene_bands(tiler.tile_rows(int(info.height)))
        latest = ledger.latest()
        if still_done(latest.get(merge_item), config):
            pending: list[int] = []
        else:
            pending = [i for i in range(len(bands)) if not still_done(latest.get(_band_item(job.name, i)), config)]
            rows = sum(bands[i][1] - bands[i][0] for i in pending)  # the band files still to write, then the merge
            check_disk_space(out_dir, product_bytes(job.outputs, rows, w),
                             f"the band files of the {h}x{w} scene {job.left} ({len(job.outputs.items())} "
                             f"product(s), {rows} rows)", then=product_bytes(job.outputs, h, w),
                             then_what="its merged outputs")
        ensure_folder(parts, "band folder")
        lease.add_cleaning(out_dir, lambda: remove_stale_temps(out_dir))
        return {"token": uuid.uuid4().hex[:12], "bands": bands, "pending": pending,
                "merged": not pending and still_done(latest.get(merge_item), config)}

    shared = ctx.share(plan)
    token, bands, pending = shared["token"], [tuple(b) for b in shared["bands"]], shared["pending"]
    n = len(pending)
    mine = pending[ctx.rank * n // ctx.world_size:(ctx.rank + 1) * n // ctx.world_size]
    items = [_band_item(job.name, i) for i in pending]
    progress = Progress(ledger, token, items, len(bands), "bands", settings.progress) if ctx.is_main else None
    with progress if progress is not None else contextlib.nullcontext():
        norm, norm_error = _shared_scene_norm(ctx, tiler.model, job, settings.nodata)  # every rank: a collective
        if mine:
            try:
                if norm_error is not None:
                    raise RsadaptError(norm_error)
                _predict_bands(tiler, job, bands, mine, parts, settings, ledger, token, config, norm)
            except (Exception, SystemExit) as exc:  # noqa: BLE001 - recorded; the scene is redone on a rerun
                if isinstance(exc, MemoryError):
                    raise
                message = one_line(exc)
                report_failure(f"scene {job.name} ({job.left}), rank {ctx.rank}", message)
                recorded = {r["item"] for r in ledger.entries() if r.get("run") == token}
                for i in mine:
                    if _band_item(job.name, i) not in recorded:
                        ledger.append({"item": _band_item(job.name, i), "label": f"{job.name} band {i}",
                                       "kind": "band", "status": "failed", "run": token, "config": config,
                                       "error": message})
        if progress is None:
            return {"rank": ctx.rank, "bands": len(mine)}
        rows = progress.wait()
    failed = {k: r.get("error", "") for k, r in rows.items() if r.get("status") != "done"}
    seconds = time.perf_counter() - start
    mpx = sum(float(r.get("mpx", 0.0)) for r in rows.values() if r.get("status") == "done")
    result = None
    if not failed and not shared["merged"]:
        try:
            result = _merge(job, bands, parts, settings, model, ledger, token, config)
        except (Exception, SystemExit) as exc:  # noqa: BLE001
            failed[merge_item] = one_line(exc)
            report_failure(f"scene {job.name} ({job.left}), merge", failed[merge_item])
            ledger.append({"item": merge_item, "label": f"{job.name} merge", "kind": "merge", "status": "failed",
                           "run": token, "config": config, "error": failed[merge_item]})
        seconds = time.perf_counter() - start
    summary = {"item": f"run:{token}", "kind": "run", "run": token, "status": "done" if not failed else "failed",
               "scenes": 1, "bands": len(bands), "predicted_bands": n - len(failed) + (merge_item in failed),
               "skipped_bands": len(bands) - n, "failed": len(failed), "merge_failed": merge_item in failed,
               "failures": failed, "mpx": mpx, "seconds": seconds,
               "mpx_per_s": mpx / seconds if seconds > 0 else 0.0, "processes": ctx.world_size}
    ledger.append(summary)
    summary["results"] = [result] if result else []
    return summary


def _shared_scene_norm(ctx, model, job: SceneJob, nodata: float | None = None):
    """``(scene statistics, None)`` for a model normalised per image (``(None, None)`` otherwise), each
    rank summing every world-size-th band of 512 rows of both views instead of every rank reading the
    whole scene; the parts are added in row order, so the numbers are the single process's exactly.
    ``(None, reason)`` when a view cannot be read (on every rank: the error is shared, not a hang)."""
    from ..io import open_raster

    if not _uses_image_normalization(model):
        return None, None
    try:
        with open_raster(job.left) as left, open_raster(job.right) as right:
            views = []
            for path, raster in ((job.left, left), (job.right, right)):
                bands = list(row_bands(raster.shape[0], STATS_ROWS))
                views.append((len(bands), raster.shape[2], band_sums(raster, bands[ctx.rank::ctx.world_size],
                                                                     input_nodata(path, nodata))))
        payload: tuple = ("ok", views)
    except Exception as exc:  # noqa: BLE001 - reported as the scene's failure
        payload = ("error", f"{job.left}: {one_line(exc)}")
    gathered = ctx.gather(payload)
    errors = [p[1] for p in gathered if p[0] == "error"]
    if errors:
        return None, errors[0]
    stats = []
    for v in range(2):
        n, channels = gathered[0][1][v][:2]
        ordered = [None] * n
        for rank, (_, views) in enumerate(gathered):
            for j, part in zip(range(rank, n, len(gathered)), views[v][2]):
                ordered[j] = part
        stats.append(stats_from_sums(ordered, channels))
    return _SceneNorm(*stats), None


def _predict_bands(tiler: TiledPredictor, job: SceneJob, bands, mine: list[int], parts: Path,
                   settings: RunSettings, ledger: Ledger, token: str, config: str, norm=None) -> None:
    """Predict the tile rows touching this rank's bands; finish, save and record each band as soon as the
    last tile row touching it is done."""
    from ..io import open_raster

    o = job.outputs
    left_nodata, right_nodata = input_nodata(job.left, settings.nodata), input_nodata(job.right, settings.nodata)
    spec = row_spec(tiler.model, left_nodata, right_nodata, settings.lr_threshold)
    with open_raster(job.left) as left, open_raster(job.right) as right:
        h, w = check_pair(job.left, job.right, left, right)
        if ledger.rank == 0:
            warn_nonfinite(job.left, left)
            warn_nonfinite(job.right, right)
        tile_rows = tiler.tile_rows(h)
        if [tuple(b) for b in scene_bands(tile_rows)] != [tuple(b) for b in bands]:
            raise RsadaptError(f"{job.left}: the scene's size changed since the run was planned")
        touch = {i: touching_rows(tile_rows, bands[i]) for i in mine}
        last = {i: max(touch[i]) for i in mine}
        needed = sorted({j for i in mine for j in touch[i]})
        sums = {i: BandSums(*bands[i], w) for i in mine}  # a band's maps are allocated at its first tile
        clock = [time.perf_counter()]  # a band's seconds: since this rank finished its previous one

        def accumulate(view, y0, y1, x0, x1, weighted, weights):
            for band in sums.values():
                band(view, y0, y1, x0, x1, weighted, weights)

        def on_row_done(j: int) -> None:
            for i in mine:
                if last[i] == j:
                    with tiler.read_lock:  # the next tiles are being read in another thread
                        _finish_band(i, sums.pop(i).sums(), left, right, bands[i], spec, o, parts, job, ledger,
                                     token, config, time.perf_counter() - clock[0])
                    clock[0] = time.perf_counter()

        if norm is None:
            norm = tiler.scene_norm(left, right, left_nodata, right_nodata)
        views = o.views
        tiler.run(left, right, accumulate=accumulate, want_right="right" in views, left_nodata=left_nodata,
                  right_nodata=right_nodata, want_confidence="confidence" in views, rows=needed,
                  on_row_done=on_row_done, norm=norm)


def _finish_band(i, buf, left, right, band, spec, outputs, parts, job, ledger, token, config, seconds) -> None:
    y0, y1 = band
    w = left.shape[1]
    rows = finish_rows(buf, read_rows(left, y0, y1), read_rows(right, y0, y1) if outputs.needs_right else None, spec,
                       [name for name, _ in outputs.items()])
    files = {}
    for name, array in rows.items():
        path = _band_file(parts, i, name)
        _save_npy(path, array)
        files[str(Path(os.path.abspath(path)))] = sha256_file(path)
    ledger.append({"item": _band_item(job.name, i), "label": f"{job.name} band {i} (rows {y0}-{y1})", "kind": "band",
                   "status": "done", "run": token, "config": config, "rows": [y0, y1], "outputs": files,
                   "mpx": (y1 - y0) * w / 1e6, "seconds": seconds})


def _merge(job: SceneJob, bands, parts: Path, settings: RunSettings, model, ledger: Ledger, token: str,
           config: str) -> dict[str, Any]:
    """Rank 0: the scene's GeoTIFFs from its band files; the band files are removed once they are written."""
    from ..io import image_info

    started = time.perf_counter()
    info = image_info(job.left)
    h, w = int(info.height), int(info.width)
    o = job.outputs
    names = [name for name, _ in o.items()]
    maps = {(i, p): np.load(_band_file(parts, i, p), mmap_mode="r") for i in range(len(bands)) for p in names}

    def rows_of(y0: int, y1: int, output: Output) -> np.ndarray:
        pieces = []
        for i, (b0, b1) in enumerate(bands):
            lo, hi = max(y0, b0), min(y1, b1)
            if lo < hi:
                pieces.append(np.asarray(maps[(i, output.name)][lo - b0:hi - b0]))
        return np.concatenate(pieces, axis=0)

    write_products(o, rows_of, h, w, job.left, job.right)
    maps.clear()  # the band files are unmapped before they are removed
    ledger.append({"item": f"{job.name}#merge", "label": f"{job.name} merge", "kind": "merge", "status": "done",
                   "run": token, "config": config,
                   "outputs": checksums(Path(os.path.abspath(p)) for _, p in o.items()),
                   "seconds": time.perf_counter() - started})
    for path in parts.glob("band*.npy"):
        path.unlink()
    try:
        parts.rmdir()
        parts.parent.rmdir()
    except OSError:
        pass
    return {"left": str(job.left), "right": str(job.right), **o.summary(), "height": h, "width": w}
