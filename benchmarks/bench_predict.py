"""Tiled ``predict`` on a large synthetic scene: throughput (Mpx/s) and peak resident memory.

    python benchmarks/bench_predict.py [--sizes 8192] [--tile 1024] [--overlap 128]
                                       [--arch hmsmnet_tiny | pipeline] [--device cpu]

The scene (a textured 3-band uint8 pair, right view shifted by 3 px) is written tile by tile as a
deflate-compressed tiled TIFF, so neither writing nor reading it holds the scene in memory. Each
prediction runs in a fresh child process; its peak RSS (``ru_maxrss``) is what is reported. Memory must
stay bounded: about one row of tiles (tile × width × 4 B per accumulator) plus the model's activations,
the same whatever the scene height.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_TILE = 512
_SHIFT = 3


def _band(y0: int, width: int, seed: int) -> np.ndarray:
    """Rows [y0, y0+512) of the base texture (extra columns for the shift), reproducible per band."""
    import cv2

    rng = np.random.default_rng(seed * 1_000_003 + y0)
    noise = rng.random((_TILE, width + 16, 3), dtype=np.float32)
    return (cv2.GaussianBlur(noise, (0, 0), 1.2) * 400 - 100).clip(1, 255).astype(np.uint8)


def write_scene(folder: Path, size: int, seed: int = 0) -> tuple[Path, Path]:
    import tifffile

    def tiles(offset: int):
        for y0 in range(0, size, _TILE):
            band = _band(y0, size, seed)[:, offset:offset + size]
            for x0 in range(0, size, _TILE):
                yield np.ascontiguousarray(band[: min(_TILE, size - y0), x0:x0 + _TILE])

    paths = []
    for name, offset in (("left", 8), ("right", 8 + _SHIFT)):
        path = folder / f"{name}_{size}.tif"
        tifffile.imwrite(path, tiles(offset), shape=(size, size, 3), dtype=np.uint8, tile=(_TILE, _TILE),
                         photometric="rgb", compression="zlib")
        paths.append(path)
    return paths[0], paths[1]


def _pipeline_model():
    """A one-convolution "network": isolates the cost of reading, tiling, blending and writing."""
    import torch

    import rsadapt

    class OneConv(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(6, 1, 3, padding=1)

        def forward(self, left, right):
            return rsadapt.StereoOutput(disparity=self.conv(torch.cat([left, right], 1) / 255.0))

    return OneConv()


def _child(args) -> None:
    import torch

    import rsadapt
    from rsadapt.predict import predict_scene
    from rsadapt.resolver import parse

    torch.set_num_threads(args.threads or max(1, int(os.environ.get("OMP_NUM_THREADS", "1"))))
    args.prefetch = int(args.prefetch)
    if args.arch == "pipeline":
        model = _pipeline_model().eval().to(args.device)
    elif parse(args.arch).kind != "arch":  # a zoo model with its weights
        model = rsadapt.create_model(args.arch, pretrained=True).eval().to(args.device)
    else:
        net = rsadapt.create_model(args.arch, disp_range=(-16, 16), in_chans=3)
        model = rsadapt.adapt(net, disp_range=(-16, 16), normalization="image").eval().to(args.device)
    from rsadapt.predict import tiling

    tiling.PREFETCH_TILES = args.prefetch
    summary = predict_scene(model, args.left, args.right, args.out, tile=args.tile, overlap=args.overlap,
                            device=args.device, progress=False)
    summary["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(summary))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="8192", help="comma-separated scene sizes (square), e.g. 2048,8192")
    p.add_argument("--tile", type=int, default=1024)
    p.add_argument("--overlap", type=int, default=128)
    p.add_argument("--arch", default="hmsmnet_tiny",
                   help="zoo tag (with its weights), registered architecture (untrained), or 'pipeline' (one conv: I/O + tiling cost only)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--prefetch", default="2", help="comma list of tiles read ahead of the network (0: none, the "
                   "reads wait for the network), each measured on the same scene")
    p.add_argument("--threads", type=int, default=None, help="torch threads of the prediction (default: "
                   "OMP_NUM_THREADS, else 1)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--left")
    p.add_argument("--right")
    p.add_argument("--out")
    args = p.parse_args()
    if args.child:
        _child(args)
        return
    with tempfile.TemporaryDirectory(prefix="rsadapt-bench-") as tmp:
        folder = Path(tmp)
        for size in (int(s) for s in args.sizes.split(",")):
            start = time.perf_counter()
            left, right = write_scene(folder, size)
            written = time.perf_counter() - start
            for prefetch in args.prefetch.split(","):
                cmd = [sys.executable, __file__, "--child", "--left", str(left), "--right", str(right),
                       "--out", str(folder / f"disp_{size}.tif"), "--tile", str(args.tile), "--overlap",
                       str(args.overlap), "--arch", args.arch, "--device", args.device, "--prefetch", prefetch]
                if args.threads:
                    cmd += ["--threads", str(args.threads)]
                start_cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
                proc = subprocess.run(cmd, capture_output=True, text=True)
                end_cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
                if proc.returncode != 0:
                    sys.exit(proc.stderr)
                r = json.loads(proc.stdout.strip().splitlines()[-1])
                cpu = (end_cpu.ru_utime + end_cpu.ru_stime) - (start_cpu.ru_utime + start_cpu.ru_stime)
                scene_mb = size * size * 3 / 2**20
                disp_mb = size * size * 4 / 2**20
                print(f"{size}x{size} ({args.arch}, tile {r['tile']} overlap {r['overlap']}, {r['tiles']} tiles, "
                      f"{args.device}, {args.threads or os.environ.get('OMP_NUM_THREADS', '1')} thread(s), prefetch "
                      f"{prefetch}): {r['mpx_per_s']:.3f} Mpx/s, {r['seconds']:.1f} s, child CPU {cpu:.1f} s "
                      f"(whole process), peak RSS {r['peak_rss_mb']:.0f} MB (scene {scene_mb:.0f} MB per view, "
                      f"full disparity {disp_mb:.0f} MB; scene written in {written:.1f} s)", flush=True)
            for f in folder.glob(f"*_{size}.tif"):
                f.unlink()


if __name__ == "__main__":
    main()
