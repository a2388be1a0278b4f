"""Raster I/O speed of the two engines behind rsadapt.io: tifffile and GDAL (rasterio).

Reads a synthetic WorldView-3-like scene (11-bit DN in uint16, 3 bands) and a float32 disparity stored three
ways (uncompressed strips, deflate strips, deflate 256² tiles), whole and as random 512² windows, through
``rsadapt.io.read_image`` / ``open_raster`` with ``engine="tifffile"`` and ``engine="rasterio"``; then writes
the disparity as a tiled deflate GeoTIFF with tifffile (what rsadapt wrote before GDAL) and with
``rsadapt.io.write_geotiff`` (GDAL: one thread, every thread, COG). Prints MB/s of decoded pixels (best of
``--repeat`` runs) and what ``engine="auto"`` picks for each file.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_io.py [--size 4096] [--repeat 3] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rsadapt.io import open_raster, read_image, write_geotiff  # noqa: E402
from rsadapt.io.gdal import default_threads  # noqa: E402


def scene(size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Smooth terrain-like texture plus sensor noise (compresses like real imagery, not like white noise)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    base = 900 + 400 * np.sin(y / 37.0) * np.cos(x / 53.0) + 200 * np.sin((x + y) / 211.0)
    img = np.stack([base * f for f in (1.0, 0.9, 0.8)], axis=2)
    img = np.clip(img + rng.normal(0, 25, img.shape), 0, 2047).astype(np.uint16)
    disp = (8 * np.sin(x / 97.0) + 4 * np.cos(y / 61.0) + rng.normal(0, 0.3, (size, size))).astype(np.float32)
    disp[rng.random((size, size)) < 0.02] = -999.0
    return img, disp


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def write_layouts(folder: Path, name: str, data: np.ndarray) -> dict[str, Path]:
    import tifffile

    arr = data if data.ndim == 3 else data[:, :, None]
    photometric = "minisblack"
    out = {}
    for layout, kwargs in (("raw strips", {}), ("deflate strips", {"compression": "adobe_deflate", "rowsperstrip": 16}),
                           ("deflate tiles", {"compression": "adobe_deflate", "tile": (256, 256)})):
        path = folder / f"{name}_{layout.replace(' ', '_')}.tif"
        tifffile.imwrite(path, arr if arr.shape[2] > 1 else arr[:, :, 0], photometric=photometric,
                         planarconfig="contig" if arr.shape[2] > 1 else None, **kwargs)
        out[layout] = path
    return out


def bench_reads(files: dict[str, Path], nbytes: int, repeat: int, windows: int, rng) -> list[dict]:
    rows = []
    for layout, path in files.items():
        with open_raster(path) as r:
            auto = r.mode
            h, w = r.shape[:2]
        boxes = [(int(y), int(x)) for y, x in zip(rng.integers(0, h - 512, windows), rng.integers(0, w - 512, windows))]
        win_bytes = windows * 512 * 512 * nbytes // (h * w)
        row = {"file": path.name, "layout": layout, "auto_mode": auto}
        for engine in ("tifffile", "rasterio"):
            t = best_of(lambda: read_image(path, engine=engine), repeat)
            row[f"read_{engine}_MBps"] = nbytes / 1e6 / t

            def windowed():
                with open_raster(path, engine=engine) as r:
                    for y, x in boxes:
                        r.read_window(y, y + 512, x, x + 512)

            t = best_of(windowed, repeat)
            row[f"window_{engine}_MBps"] = win_bytes / 1e6 / t
        rows.append(row)
    return rows


def bench_writes(folder: Path, disp: np.ndarray, repeat: int) -> list[dict]:
    import tifffile

    nbytes = disp.nbytes
    threads = default_threads()
    cases = {
        "tifffile deflate tiles (before)": lambda p: tifffile.imwrite(p, disp, photometric="minisblack",
                                                                      compression="adobe_deflate", tile=(256, 256)),
        "GDAL deflate tiles, 1 thread": lambda p: write_geotiff(p, disp, nodata=-999.0, threads=1),
        f"GDAL deflate tiles, {threads} threads": lambda p: write_geotiff(p, disp, nodata=-999.0, threads=threads),
        f"GDAL COG, {threads} threads": lambda p: write_geotiff(p, disp, nodata=-999.0, cog=True, threads=threads),
    }
    rows = []
    for i, (name, fn) in enumerate(cases.items()):
        path = folder / f"w{i}.tif"
        t = best_of(lambda: fn(path), repeat)
        rows.append({"writer": name, "write_MBps": nbytes / 1e6 / t, "file_MB": path.stat().st_size / 1e6})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=4096, help="scene side in pixels (default 4096)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measure; the best is kept")
    ap.add_argument("--windows", type=int, default=32, help="random 512x512 windows per windowed measure")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    if args.size < 1024:
        ap.error("--size must be at least 1024")
    import rasterio
    import tifffile

    img, disp = scene(args.size)
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory(prefix="rsadapt-bench-io-") as tmp:
        folder = Path(tmp)
        reads = bench_reads(write_layouts(folder, "image", img), img.nbytes, args.repeat, args.windows, rng)
        reads += bench_reads(write_layouts(folder, "disp", disp), disp.nbytes, args.repeat, args.windows, rng)
        writes = bench_writes(folder, disp, args.repeat)
    env = {"size": args.size, "tifffile": tifffile.__version__, "rasterio": rasterio.__version__,
           "gdal": rasterio.__gdal_version__, "cpus": default_threads(), "omp_threads": os.environ.get("OMP_NUM_THREADS")}
    print(f"# {args.size}x{args.size} scene; tifffile {env['tifffile']}, rasterio {env['rasterio']} (GDAL {env['gdal']}), "
          f"{env['cpus']} CPU(s); MB/s of decoded pixels, best of {args.repeat}")
    print(f"{'file':34} {'auto':8} {'read tifffile':>14} {'read GDAL':>10} {'win tifffile':>13} {'win GDAL':>9}")
    for r in reads:
        print(f"{r['file']:34} {r['auto_mode']:8} {r['read_tifffile_MBps']:14.0f} {r['read_rasterio_MBps']:10.0f} "
              f"{r['window_tifffile_MBps']:13.0f} {r['window_rasterio_MBps']:9.0f}")
    print(f"\n{'writer (float32 disparity)':34} {'MB/s':>8} {'file MB':>8}")
    for r in writes:
        print(f"{r['writer']:34} {r['write_MBps']:8.0f} {r['file_MB']:8.1f}")
    if args.json:
        args.json.write_text(json.dumps({"env": env, "reads": reads, "writes": writes}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
