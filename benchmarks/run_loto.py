"""Train and adapt the leave-one-tile-out fold models that bench_accuracy.py scores.

    python benchmarks/run_loto.py --recipe zoo/recipes/hmsmnet_lite.us3d.json --tag hmsmnet_lite.us3d \
        [--tiles T1,T2] [--stage train|adapt|all] [--parallel 2] [--adapt-from TAG] [--init-from TAG] [--runs runs/loto]

For each scored tile T:
- ``train``: ``rsadapt train`` with the recipe, its ``realtex`` training and validation specs extended by
  ``&exclude=T`` (so neither T's images nor its LiDAR are read); the final model goes to
  ``benchmarks/loto/<tag>/T/zero_shot`` with ``timing.json`` (the run's CPU seconds, one thread);
- ``adapt``: ``rsadapt adapt`` on T's pair alone (a list file; no ground truth read) starting from that
  fold model (or, with ``--adapt-from TAG``, from a zoo model that never saw the shared tiles), into
  ``benchmarks/loto/<tag>/T/adapted``.

Each run is one process with one thread (OMP_NUM_THREADS=1); ``--parallel`` runs that many at once.
A run folder that already holds a checkpoint is resumed (``rsadapt train --resume``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOTO_DIR = ROOT / "benchmarks" / "loto"
RSADAPT = [sys.executable, "-m", "rsadapt"]


def tiles_of(data: Path) -> list[str]:
    return sorted(p.name[: -len("_LEFT_RGB.tif")] for p in data.rglob("*_LEFT_RGB.tif"))


def list_file(data: Path, tile: str, folder: Path) -> Path:
    left = next(data.rglob(f"{tile}_LEFT_RGB.tif"))
    right = next(data.rglob(f"{tile}_RIGHT_RGB.tif"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{tile}.txt"
    path.write_text(f"{left.resolve()} {right.resolve()}\n")
    return path


def train_command(recipe: Path, tile: str, run: Path, init: Path | None = None) -> list[str]:
    cfg = json.loads(recipe.read_text())
    if (run / "checkpoints").is_dir() and any((run / "checkpoints").iterdir()):
        return RSADAPT + ["train", "--resume", "--out", str(run), "--quiet"]
    sets = [f'data.train="{cfg["data"]["train"]}&exclude={tile}"', f'data.val="{cfg["data"]["val"]}&exclude={tile}"']
    if init is not None:  # go on from this fold's model (it never saw the tile either)
        sets.append(f'model.arch="{init.resolve()}"')
    cmd = RSADAPT + ["train", "--config", str(recipe), "--out", str(run), "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def run_all(jobs: list[tuple[list[str], Path, callable]], parallel: int) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    pending, running = list(jobs), {}
    while pending or running:
        while pending and len(running) < parallel:
            cmd, log, done = pending.pop(0)
            log.parent.mkdir(parents=True, exist_ok=True)
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=open(log, "a"), stderr=subprocess.STDOUT)
            running[proc.pid] = (proc, time.time(), done, cmd)
            print(f"started {' '.join(cmd[2:5])} … (log {log})", flush=True)
        pid, status, usage = os.wait4(-1, 0)
        if pid not in running:
            continue
        proc, t0, done, cmd = running.pop(pid)
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            print(f"FAILED ({code}): {' '.join(cmd)}", flush=True)
            continue
        done(usage.ru_utime + usage.ru_stime, time.time() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", type=Path)
    ap.add_argument("--tag", required=True, help="the zoo tag the fold models stand for")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared/data/us3d-jax")
    ap.add_argument("--tiles", help="comma list (default: every tile under --data)")
    ap.add_argument("--stage", choices=("train", "adapt", "all"), default="all")
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--adapt-from", help="adapt this zoo model instead of the fold model")
    ap.add_argument("--init-from", help="train each fold on from the fold model of this LOTO tag (its CPU "
                                        "seconds are added to the new fold's cost)")
    ap.add_argument("--adapt-args", default="", help="extra arguments for rsadapt adapt")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "loto")
    args = ap.parse_args()
    tiles = args.tiles.split(",") if args.tiles else tiles_of(args.data)
    if not tiles:
        sys.exit(f"run_loto: no *_LEFT_RGB.tif under {args.data}")

    def keep(src: Path, dst: Path, extra: dict):
        def done(cpu: float, wall: float) -> None:
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(src, dst)
            report = src.parent / "report.json"
            if report.is_file():  # rsadapt adapt's report (CE curve, vertical offsets)
                shutil.copy2(report, dst / "adapt_report.json")
            prior = extra.get("prior_cpu_seconds", 0.0)
            (dst / "timing.json").write_text(json.dumps({"cpu_seconds": cpu + prior, "wall_seconds": wall,
                                                         "threads": 1, **extra}, indent=1))
            print(f"done {dst} ({cpu + prior:.0f} CPU s)", flush=True)
        return done

    if args.stage in ("train", "all"):
        if args.recipe is None:
            sys.exit("run_loto: --recipe is needed for the train stage")
        jobs = []
        for t in tiles:
            run = args.runs / args.tag / t
            extra = {"recipe": str(args.recipe), "excluded_tile": t}
            init = None
            if args.init_from:
                init = LOTO_DIR / args.init_from / t / "zero_shot"
                timing = init / "timing.json"
                if not timing.is_file():
                    sys.exit(f"run_loto: --init-from {args.init_from}: no fold model with timing.json at {init}")
                extra.update(init_from=str(init.relative_to(ROOT)),
                             prior_cpu_seconds=json.loads(timing.read_text())["cpu_seconds"])
            jobs.append((train_command(args.recipe, t, run, init), run.with_suffix(".log"),
                         keep(run / "final", LOTO_DIR / args.tag / t / "zero_shot", extra)))
        run_all(jobs, args.parallel)
    if args.stage in ("adapt", "all"):
        from rsadapt.model_name import local_dir

        jobs = []
        for t in tiles:
            start = args.adapt_from or local_dir(LOTO_DIR / args.tag / t / "zero_shot")
            out = args.runs / args.tag / f"{t}-adapt"
            if out.exists():
                shutil.rmtree(out)
            spec = f"list:{list_file(args.data, t, args.runs / 'lists')}"
            cmd = RSADAPT + ["adapt", "--dataset", spec, "--model", start, "--out", str(out), "--quiet"]
            cmd += args.adapt_args.split()
            jobs.append((cmd, out.with_suffix(".log"),
                         keep(out / "final", LOTO_DIR / args.tag / t / "adapted", {"adapted_on": t, "from": start})))
        run_all(jobs, args.parallel)


if __name__ == "__main__":
    main()
