"""``predict --batch`` over the ranks of a torchrun run (:mod:`rsadapt.predict.distributed`): rank 0 reads
the ledger, keeps the scenes not done yet and deals them out, largest first, to the least loaded rank
(pixel counts from the file headers); each rank predicts its scenes with
:func:`rsadapt.predict.scene.predict_scene`, so each output is the one a single process writes.
"""
from __future__ import annotations

import contextlib
import os
import time
import uuid
from pathlib import Path
from typing import Any

from ..utils import ensure_folder
from .batch import SceneJob
from .distributed import Progress, RunSettings, one_line, remove_stale_temps, report_failure
from .lease import FolderLease
from .ledger import Ledger, checksums, still_done
from .scene import predict_scene


def _pixels(job: SceneJob) -> int:
    from ..io import image_info

    try:
        info = image_info(job.left)
        return int(info.height) * int(info.width)
    except Exception:  # noqa: BLE001 - a broken scene fails (and is reported) when its turn comes
        return 0


def deal(weights: list[int], world: int) -> list[int]:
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
        lease.add_cleaning(out_dir, lambda: remove_stale_temps(out_dir))
        latest = ledger.latest()
        pending = [i for i, job in enumerate(jobs) if not still_done(latest.get(job.name), config)]
        owners = deal([_pixels(jobs[i]) for i in pending], ctx.world_size)
        return {"token": uuid.uuid4().hex[:12], "pending": pending, "owners": owners}

    shared = ctx.share(plan)
    token, pending = shared["token"], shared["pending"]
    mine = [i for i, r in zip(pending, shared["owners"]) if r == ctx.rank]
    progress = Progress(ledger, token, [jobs[i].name for i in pending], len(jobs), "scenes",
                        settings.progress) if ctx.is_main else None
    with progress if progress is not None else contextlib.nullcontext():
        for i in mine:
            _run_scene_job(model, jobs[i], settings, ledger, token, config, tile_progress=False)
        if progress is None:
            return {"rank": ctx.rank, "scenes": len(mine)}
        rows = progress.wait()
    return _summary(rows, [jobs[i].name for i in pending], len(jobs), time.perf_counter() - start, ctx.world_size,
                    ledger, token)


def _run_scene_job(model, job: SceneJob, settings: RunSettings, ledger: Ledger, token: str, config: str,
                   tile_progress) -> dict[str, Any]:
    o = job.outputs
    started = time.perf_counter()
    try:
        result = predict_scene(model, job.left, job.right, o.disp, **o.keywords(), progress=tile_progress,
                               **settings.scene_kwargs())
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - one broken scene must not stop the others
        if isinstance(exc, MemoryError):
            raise
        message = one_line(exc)
        report_failure(f"scene {job.name} ({job.left})", message)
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
