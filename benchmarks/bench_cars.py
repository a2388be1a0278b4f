"""CARS's own dense matching (Pandora census + SGM) against rsadapt zoo models as CARS's dense-matching method,
end to end (RPC sensors to DSM) on the shared Gizeh Pléiades pair.

    .venv-cars/bin/python benchmarks/bench_cars.py [--models hmsmnet_lite.us3d ...] [--workers 2]
                                                    [--out benchmarks/cars-out] [--json results.json]

Runs ``cars`` once per row, one after the other, each with CARS's multiprocessing orchestrator and ``--workers``
workers, and prints its wall time, the time CARS's workers spent in dense matching (the sum over tiles, from
CARS's profiling log) and its DSM's agreement with ``../shared/data/cars-gizeh/reference/dsm_cars_pandora.tif``
(CARS 1.3.0's default pipeline): median and 90th percentile of |Δz| over the pixels valid in both, the DSM's
valid fraction and how much of the reference's valid area it covers. Rows:

- ``pandora (CARS default)``: the configuration that made the reference (only the sensors and the pairing);
- ``pandora (narrow range)``: the same with the sparse-matching range the rsadapt rows need
  (``disparity_bounds_estimation`` margins of 100 m instead of 500 / 1000 m: the pair's [-28, 29] px instead of
  [-174, 94]), so that both methods search the same range;
- ``rsadapt MODEL``: ``dense_matching: {method: rsadapt, model: MODEL}`` with that narrow range.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rasterio

ROOT = Path(__file__).resolve().parents[1]
GIZEH = ROOT.parent / "shared" / "data" / "cars-gizeh"
NARROW = {"tie_points": {"applications": {"all": {"sparse_matching": {
    "disparity_bounds_estimation": {"lower_margin": 100, "upper_margin": 100}}}}}}
MATCHING = re.compile(r"%basic_dense_matching_wrapper%: %([0-9.]+)% s")


def config(out_dir: Path, workers: int, *, dense_matching: dict | None, narrow: bool) -> dict:
    sensors = {name: {"image": str(GIZEH / f"{stem}.tif"), "geomodel": str(GIZEH / f"{stem}.geom")}
               for name, stem in (("left", "img1_crop"), ("right", "img2_crop"))}
    conf = {"input": {"sensors": sensors, "pairing": [["left", "right"]]}, "output": {"directory": str(out_dir)},
            "orchestrator": {"mode": "multiprocessing", "nb_workers": workers}}
    if narrow:
        conf.update(json.loads(json.dumps(NARROW)))
    if dense_matching:
        conf["surface_modeling"] = {"applications": {"all": {"dense_matching": dense_matching}}}
    return conf


def read_dsm(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with rasterio.open(path) as ds:
        z = ds.read(1).astype(np.float64)
        valid = np.isfinite(z) if ds.nodata is None else (z != ds.nodata) & np.isfinite(z)
    return z, valid


def agreement(dsm: Path, reference: Path) -> dict:
    z, valid = read_dsm(dsm)
    z_ref, valid_ref = read_dsm(reference)
    common = valid & valid_ref
    dz = np.abs(z[common] - z_ref[common])
    return {"median_abs_dz_m": float(np.median(dz)), "p90_abs_dz_m": float(np.percentile(dz, 90)),
            "valid_fraction": float(valid.mean()), "covers_reference": float(common.sum() / valid_ref.sum())}


def run_cars(name: str, conf: dict, work: Path) -> dict:
    folder = work / re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    conf["output"]["directory"] = str(folder / "out")
    path = folder / "conf.json"
    path.write_text(json.dumps(conf, indent=1))
    cars = Path(sys.executable).with_name("cars")
    start = time.perf_counter()
    with open(folder / "cars.log", "w") as log:
        proc = subprocess.run([str(cars), str(path), "--logtype", "plain"], stdout=log, stderr=subprocess.STDOUT,
                              cwd=folder, env={**os.environ, "OMP_NUM_THREADS": "1"})
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        tail = (folder / "cars.log").read_text(errors="replace").splitlines()[-5:]
        raise SystemExit(f"bench_cars: {name}: cars failed ({proc.returncode}):\n" + "\n".join(tail))
    return {"name": name, "seconds": seconds, "matching_seconds": matching_seconds(folder / "out"),
            **agreement(folder / "out" / "dsm" / "dsm.tif", GIZEH / "reference" / "dsm_cars_pandora.tif")}


def matching_seconds(out_dir: Path) -> float:
    """Seconds CARS's workers spent in dense matching, summed over tiles (CARS's worker logs repeat each line
    once per handler they accumulated: a line counts once)."""
    lines = {line for log in (out_dir / "logs").rglob("profiling.log")
             for line in log.read_text(errors="replace").splitlines() if "%basic_dense_matching_wrapper%" in line}
    return sum(float(m.group(1)) for line in lines for m in MATCHING.finditer(line))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["hmsmnet_lite.us3d"], help="zoo tags or local-dir:DIR")
    ap.add_argument("--workers", type=int, default=2, help="CARS multiprocessing workers (default 2: two cores)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "cars-out"), help="CARS output folders")
    ap.add_argument("--skip-pandora", action="store_true", help="only the rsadapt rows")
    ap.add_argument("--rsadapt-option", action="append", default=[], metavar="KEY=JSON",
                    help="more dense_matching keys for the rsadapt rows, e.g. lr_check=false or tta='\"vflip\"'")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    if not (GIZEH / "img1_crop.tif").is_file():
        raise SystemExit(f"bench_cars: the shared Gizeh pair is not here: {GIZEH}")
    extra = {}
    for item in args.rsadapt_option:
        key, _, value = item.partition("=")
        extra[key] = json.loads(value)
    work = Path(args.out)
    plans = []
    if not args.skip_pandora:
        plans += [("pandora (CARS default)", None, False), ("pandora (narrow range)", None, True)]
    plans += [(f"rsadapt {model}", {"method": "rsadapt", "model": model, **extra}, True) for model in args.models]
    rows = []
    for name, dense, narrow in plans:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        rows.append(run_cars(name, config(work, args.workers, dense_matching=dense, narrow=narrow), work))
    print(f"\nCARS end to end on the Gizeh pair (801x301 Pléiades pan, RPC), {args.workers} multiprocessing workers; "
          f"agreement with CARS 1.3.0's default DSM")
    print(f"{'method':34s} {'wall s':>7s} {'match s':>8s} {'med|dz| m':>10s} {'p90 m':>7s} {'valid':>7s} "
          f"{'covers ref':>10s}")
    for r in rows:
        print(f"{r['name']:34s} {r['seconds']:7.1f} {r['matching_seconds']:8.1f} {r['median_abs_dz_m']:10.2f} "
              f"{r['p90_abs_dz_m']:7.2f} {r['valid_fraction']:7.1%} {r['covers_reference']:10.1%}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
