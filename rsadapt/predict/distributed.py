"""``predict`` over several processes and machines (torchrun), resumable, with a ledger in ``--out-dir``.

Launched as ``torchrun --nproc_per_node N [--nnodes ...] -m rsadapt predict ... --out-dir DIR``, the ranks
set up the process group the trainer uses (:func:`rsadapt.train.distributed.setup_distributed`: gloo on
CPU, nccl on GPUs, one GPU per local rank). Without torchrun the same code runs as one process.

- ``--batch``: rank 0 reads the ledger, keeps the scenes not done yet and deals them out, largest first,
  to the least loaded rank (pixel counts from the file headers); each rank predicts its scenes with
  :func:`rsadapt.predict.scene.predict_scene`, so each output is the one a single process writes.
- one scene (``--left/--right``): the scene's rows are cut into *bands*, one per row of tiles (band i ends
  where tile row i ends); a rank takes a run of bands and predicts every tile row that touches them, in
  the order one process would, so each pixel's blended sum is the same float32 sum: the merged GeoTIFF
  is bit-identical to the single-process output. The tile row shared by two ranks' runs is predicted by
  both (N − 1 extra tile rows in all). Bands are written to ``DIR/.parts/<scene>/`` and merged by rank 0.

Ranks talk once (rank 0 broadcasts the plan); afterwards they only append to the ledger, which rank 0
polls for its progress lines and the end of the run. A scene that fails is one ``failed`` line in the
ledger (and one ``rsadapt: error:`` line) and does not stop the others; a rerun redoes it.
"""
from __future__ import annotations

import os
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import RsadaptError
from ..utils import OutputError, ensure_folder, os_reason, sha256_file
from .batch import SceneJob
from .geometry import row_bands
from .ledger import Ledger, LedgerTail, checksums, still_done
from .lease import FolderLease
from .scene import (check_disk_space, check_georef_pair, check_pair, finish_rows, input_nodata, predict_scene,
                    product_bytes, product_spec, warn_nonfinite, write_products)
from .tiling import TiledPredictor, _SceneNorm, _uses_image_normalization, band_sums, read_rows, stats_from_sums

PARTS_DIR = ".parts"
POLL_SECONDS = 0.5


@dataclass
class RunSettings:
    """How every scene of the run is predicted (the same on every rank)."""

    tile: int
    overlap: int
    ramp: str = "linear"
    nodata: float | None = None
    lr_threshold: float = 1.0
    device: Any = None
    progress: bool = True  # rank 0's progress lines and summary on stderr
    tta: tuple[str, ...] = ()  # test-time steps per tile (rsadapt.tta)

    def scene_kwargs(self) -> dict[str, Any]:
        return dict(tile=self.tile, overlap=self.overlap, ramp=self.ramp, device=self.device, nodata=self.nodata,
                    lr_threshold=self.lr_threshold, tta=self.tta)

    def ledger_settings(self) -> dict[str, Any]:
        return dict(tile=self.tile, overlap=self.overlap, ramp=self.ramp, nodata=self.nodata,
                    lr_threshold=self.lr_threshold, **({"tta": ",".join(self.tta)} if self.tta else {}))


def process_group(device):
    """The trainer's torchrun context (rank, world size; gloo / nccl), and the device of this rank."""
    import torch

    from ..train.distributed import setup_distributed

    dev = torch.device(device) if device is not None else torch.device("cpu")
    ctx = setup_distributed(dev)
    if ctx.enabled and dev.type == "cuda":
        dev = torch.device("cuda", ctx.local_rank)
    return ctx, dev


def _share(ctx, make: Callable[[], Any]) -> Any:
    """``make()`` on rank 0, its value on every rank; an error there is raised on every rank."""
    if not ctx.enabled:
        return make()
    import torch.distributed as dist

    payload: list[Any] = [None]
    error = None
    if ctx.is_main:
        try:
            payload[0] = ("ok", make())
        except Exception as exc:  # noqa: BLE001 - re-raised below, after the others have heard of it
            error = exc
            payload[0] = ("error", str(exc) if isinstance(exc, RsadaptError) else f"{type(exc).__name__}: {exc}")
    dist.broadcast_object_list(payload, src=0)
    if error is not None:
        raise error
    kind, value = payload[0]
    if kind == "error":
        raise RsadaptError(value)
    return value


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, RsadaptError) else f"{type(exc).__name__}: {text}"


CRASH_ENV = "RSADAPT_TEST_CRASH_AFTER_SCENES"  # tests: die (no clean-up) after this many scenes of a rank


def _crash_inside_next_scene(out_dir: Path) -> None:
    """Tests: leave what a process killed inside its next scene leaves (a half-written temp file) and
    exit at once, without Python's clean-up, as a SIGKILL would."""
    with open(out_dir / f".rsadapt-crash-{os.getpid()}.f32", "wb") as fh:
        fh.write(b"\0" * 4096)
    os._exit(137)


def _remove_stale_temps(folder: Path) -> None:
    """Temp files a killed run left in the output folder (accumulators, half-written TIFFs)."""
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        name = path.name
        if path.is_file() and ((name.startswith(".rsadapt-") and name.endswith(".f32")) or
                               (name.startswith(".") and name.endswith(".tmp"))):
            try:
                path.unlink()
            except OSError:
                pass


class _Progress:
    """Rank 0's view of the run: polls the ledger for this run's entries, prints one line per finished item."""

    def __init__(self, ledger: Ledger, token: str, expected: list[str], total: int, what: str, show: bool) -> None:
        self.ledger, self.token, self.expected, self.total, self.what, self.show = \
            ledger, token, set(expected), total, what, show
        self.base = total - len(expected)  # done before this run
        self.seen: dict[str, dict] = {}
        self._tail = LedgerTail(ledger)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def poll(self) -> None:
        for row in self._tail.read():
            item = row["item"]
            if row.get("run") != self.token or item not in self.expected or item in self.seen:
                continue
            self.seen[item] = row
            if self.show:
                done = self.base + len(self.seen)
                failed = sum(r.get("status") != "done" for r in self.seen.values())
                tail = (f"{row.get('mpx', 0):.2f} Mpx in {row.get('seconds', 0):.1f} s" if row.get("status") == "done"
                        else f"FAILED: {row.get('error', '')}")
                print(f"rsadapt: [{done}/{self.total} {self.what}{f', {failed} failed' if failed else ''}] "
                      f"{row.get('label', item)} (rank {row.get('rank')}): {tail}", file=sys.stderr, flush=True)

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.poll()
            self._stop.wait(POLL_SECONDS)
        self.poll()

    def wait(self) -> dict[str, dict]:
        """Block until every expected item has an entry of this run (the other ranks are still working)."""
        while len(self.seen) < len(self.expected):
            time.sleep(POLL_SECONDS)
        return dict(self.seen)


def _report_failure(label: str, error: str) -> None:
    print(f"rsadapt: error: {label}: {error}", file=sys.stderr, flush=True)


# -- batches --------------------------------------------------------------------------------------------
def _pixels(job: SceneJob) -> int:
    from ..io import image_info

    try:
        info = image_info(job.left)
        return int(info.height) * int(info.width)
    except Exception:  # noqa: BLE001 - a broken scene fails (and is reported) when its turn comes
        return 0


def _deal(weights: list[int], world: int) -> list[int]:
    """Rank of each item: largest first, each to the least loaded rank (ties: lowest rank)."""
    load = [0] * world
    owner = [0] * len(weights)
    for i in sorted(range(len(weights)), key=lambda i: (-weights[i], i)):
        r = min(range(world), key=lambda r: (load[r], r))
        owner[i] = r
        load[r] += max(weights[i], 1)
    return owner


def run_batch(model, jobs: list[SceneJob], out_dir, settings: RunSettings, ctx, config: str) -> dict[str, Any]:
    """Predict every job not done yet over the ranks of ``ctx``; returns the run's summary (rank 0; the other
    ranks return a summary of their own share)."""
    with FolderLease() as lease:  # rank 0 holds DIR while it runs: another run's clean-up leaves its files
        return _run_batch(model, jobs, Path(out_dir), settings, ctx, config, lease)


def _run_batch(model, jobs: list[SceneJob], out_dir: Path, settings: RunSettings, ctx, config: str,
               lease: FolderLease) -> dict[str, Any]:
    ledger = Ledger(out_dir, ctx.rank)
    start = time.perf_counter()

    def plan():
        ensure_folder(out_dir, "--out-dir")
        lease.add_cleaning(out_dir, lambda: _remove_stale_temps(out_dir))
        latest = ledger.latest()
        pending = [i for i, job in enumerate(jobs) if not still_done(latest.get(job.name), config)]
        owners = _deal([_pixels(jobs[i]) for i in pending], ctx.world_size)
        return {"token": uuid.uuid4().hex[:12], "pending": pending, "owners": owners}

    shared = _share(ctx, plan)
    token, pending = shared["token"], shared["pending"]
    mine = [i for i, r in zip(pending, shared["owners"]) if r == ctx.rank]
    progress = _Progress(ledger, token, [jobs[i].name for i in pending], len(jobs), "scenes",
                         settings.progress) if ctx.is_main else None
    crash_after = int(os.environ.get(CRASH_ENV, "0") or 0)
    with progress if progress is not None else _nullcontext():
        for n, i in enumerate(mine, 1):
            _run_scene_job(model, jobs[i], settings, ledger, token, config, tile_progress=False)
            if n == crash_after and n < len(mine):
                _crash_inside_next_scene(out_dir)
        if progress is None:
            return {"rank": ctx.rank, "scenes": len(mine)}
        rows = progress.wait()
    return _summary(rows, [jobs[i].name for i in pending], len(jobs), time.perf_counter() - start, ctx.world_size,
                    ledger, token)


class _nullcontext:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _run_scene_job(model, job: SceneJob, settings: RunSettings, ledger: Ledger, token: str, config: str,
                   tile_progress) -> dict[str, Any]:
    o = job.outputs
    started = time.perf_counter()
    try:
        result = predict_scene(model, job.left, job.right, o.disp, right_out=o.disp_right, confidence_out=o.confidence,
                               validity_out=o.validity, progress=tile_progress, **settings.scene_kwargs())
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - one broken scene must not stop the others
        if isinstance(exc, MemoryError):
            raise
        message = _one_line(exc)
        _report_failure(f"scene {job.name} ({job.left})", message)
        return ledger.append({"item": job.name, "label": job.name, "kind": "scene", "status": "failed",
                              "run": token, "config": config, "left": str(job.left), "right": str(job.right),
                              "error": message, "seconds": time.perf_counter() - started})
    return ledger.append({"item": job.name, "label": job.name, "kind": "scene", "status": "done", "run": token,
                          "config": config, "left": str(job.left), "right": str(job.right),
                          "outputs": checksums(Path(os.path.abspath(p)) for _, p in o.items()),
                          "mpx": result["height"] * result["width"] / 1e6, "seconds": result["seconds"],
                          "result": result})


def _summary(rows: dict[str, dict], pending: list[str], total: int, seconds: float, world: int, ledger: Ledger,
             token: str, what: str = "scenes") -> dict[str, Any]:
    done = [rows[k] for k in pending if rows[k].get("status") == "done"]
    failed = [rows[k] for k in pending if rows[k].get("status") != "done"]
    mpx = sum(float(r.get("mpx", 0.0)) for r in done)
    summary = {"item": f"run:{token}", "kind": "run", "run": token, "status": "done" if not failed else "failed",
               what: total, "predicted": len(done), "skipped": total - len(pending), "failed": len(failed),
               "failures": {r["item"]: r.get("error", "") for r in failed}, "mpx": mpx, "seconds": seconds,
               "mpx_per_s": mpx / seconds if seconds > 0 else 0.0, "processes": world,
               "results": [r.get("result") for r in done if r.get("result")]}
    ledger.append({k: v for k, v in summary.items() if k != "results"})
    return summary


# -- one scene in bands ---------------------------------------------------------------------------------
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


def _band_file(parts: Path, index: int, product: str) -> Path:
    return parts / f"band{index:05d}.{product}.npy"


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
        lease.add_cleaning(out_dir, lambda: _remove_stale_temps(out_dir))
        return {"token": uuid.uuid4().hex[:12], "bands": bands, "pending": pending,
                "merged": not pending and still_done(latest.get(merge_item), config)}

    shared = _share(ctx, plan)
    token, bands, pending = shared["token"], [tuple(b) for b in shared["bands"]], shared["pending"]
    n = len(pending)
    mine = pending[ctx.rank * n // ctx.world_size:(ctx.rank + 1) * n // ctx.world_size]
    items = [_band_item(job.name, i) for i in pending]
    progress = _Progress(ledger, token, items, len(bands), "bands", settings.progress) if ctx.is_main else None
    with progress if progress is not None else _nullcontext():
        norm, norm_error = _shared_scene_norm(ctx, tiler.model, job, settings.nodata)  # every rank: a collective
        if mine:
            try:
                if norm_error is not None:
                    raise RsadaptError(norm_error)
                _predict_bands(tiler, job, bands, mine, parts, settings, ledger, token, config, norm)
            except (Exception, SystemExit) as exc:  # noqa: BLE001 - recorded; the scene is redone on a rerun
                if isinstance(exc, MemoryError):
                    raise
                message = _one_line(exc)
                _report_failure(f"scene {job.name} ({job.left}), rank {ctx.rank}", message)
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
            failed[merge_item] = _one_line(exc)
            _report_failure(f"scene {job.name} ({job.left}), merge", failed[merge_item])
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


STATS_ROWS = 512  # rows per part of the scene statistics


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
        payload = ("error", f"{job.left}: {_one_line(exc)}")
    gathered = [payload]
    if ctx.enabled:
        import torch.distributed as dist

        gathered = [None] * ctx.world_size
        dist.all_gather_object(gathered, payload)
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
    spec = product_spec(tiler.model, o, left_nodata, right_nodata, settings.lr_threshold)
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
        sums: dict[int, dict[str, np.ndarray]] = {}
        clock = [time.perf_counter()]  # a band's seconds: since this rank finished its previous one

        def buffers(i: int) -> dict[str, np.ndarray]:
            if i not in sums:
                y0, y1 = bands[i]
                sums[i] = {"weights": np.zeros((y1 - y0, w), np.float32)}
            return sums[i]

        def accumulate(view, y0, y1, x0, x1, weighted, weights):
            for i in mine:
                b0, b1 = bands[i]
                lo, hi = max(y0, b0), min(y1, b1)
                if lo >= hi:
                    continue
                buf = buffers(i)
                if view not in buf:
                    buf[view] = np.zeros((b1 - b0, w), np.float32)
                buf[view][lo - b0:hi - b0, x0:x1] += weighted[lo - y0:hi - y0]
                if view == "left":
                    buf["weights"][lo - b0:hi - b0, x0:x1] += weights[lo - y0:hi - y0]

        def on_row_done(j: int) -> None:
            for i in mine:
                if last[i] == j:
                    with tiler.read_lock:  # the next tiles are being read in another thread
                        _finish_band(i, buffers(i), left, right, bands[i], spec, o, parts, job, ledger, token,
                                     config, time.perf_counter() - clock[0])
                    clock[0] = time.perf_counter()
                    sums.pop(i, None)

        if norm is None:
            norm = tiler.scene_norm(left, right, left_nodata, right_nodata)
        tiler.run(left, right, accumulate=accumulate, want_right=o.needs_right, left_nodata=left_nodata,
                  right_nodata=right_nodata, want_confidence=o.needs_lr, rows=needed, on_row_done=on_row_done,
                  norm=norm)


def _finish_band(i, buf, left, right, band, spec, outputs, parts, job, ledger, token, config, seconds) -> None:
    y0, y1 = band
    w = left.shape[1]
    for view in ("left", "right") if outputs.needs_right else ("left",):
        buf.setdefault(view, np.zeros((y1 - y0, w), np.float32))
    rows = finish_rows(buf, read_rows(left, y0, y1), read_rows(right, y0, y1) if outputs.needs_right else None, spec)
    files = {}
    for product, array in rows.items():
        path = _band_file(parts, i, product)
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
    products = [name for name, _ in o.items()]
    maps = {(i, p): np.load(_band_file(parts, i, p), mmap_mode="r") for i in range(len(bands)) for p in products}

    def rows_of(y0: int, y1: int, product: str) -> np.ndarray:
        pieces = []
        for i, (b0, b1) in enumerate(bands):
            lo, hi = max(y0, b0), min(y1, b1)
            if lo < hi:
                pieces.append(np.asarray(maps[(i, product)][lo - b0:hi - b0]))
        return np.concatenate(pieces, axis=0)

    write_products(o, rows_of, h, w, job.left, job.right)
    del maps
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
    result = {"left": str(job.left), "right": str(job.right), "out": str(o.disp),
              "right_out": str(o.disp_right) if o.disp_right is not None else None, "height": h, "width": w}
    for name in ("confidence", "validity"):
        if getattr(o, name) is not None:
            result[name] = str(getattr(o, name))
    return result
