"""OpenCV StereoSGBM (the DFC2019 baseline) against each zoo model on the shared US3D tiles.

    python benchmarks/bench_vs_sgbm.py [--data ../shared/data/us3d-jax] [--models PATTERN] [--threads 2]

Prints EPE, D1 (both variants) and seconds per tile, pixel-weighted over the tiles, and the ratio
of each model's EPE to SGBM's. SGBM uses the signed range through minDisparity and MODE_HH.
"""
from __future__ import annotations

import argparse
import fnmatch
import time
from pathlib import Path

import cv2
import numpy as np
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.metrics import MetricAccumulator


def sgbm_disparity(left: np.ndarray, right: np.ndarray, dmin: int, dmax: int) -> np.ndarray:
    """Left disparity in rsadapt's convention (x_right = x_left − d) from OpenCV SGBM.

    OpenCV uses the same convention (right column = x − d) and returns fixed-point d·16; invalid
    pixels come back below minDisparity and are marked NaN."""
    num = int(np.ceil((dmax - dmin) / 16.0) * 16)
    block = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=int(dmin), numDisparities=num, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, uniquenessRatio=5,
                                 speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                                 mode=cv2.STEREO_SGBM_MODE_HH)
    raw = sgbm.compute(left, right).astype(np.float32) / 16.0
    raw[raw < dmin] = np.nan
    return raw


def to_gray_u8(img: torch.Tensor, bit_depth: int) -> np.ndarray:
    arr = img.numpy().transpose(1, 2, 0)
    scale = 255.0 / float(2 ** bit_depth - 1)
    arr = np.clip(arr * scale, 0, 255).astype(np.uint8)
    return cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY) if arr.shape[2] == 3 else arr[..., 0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared/data/us3d-jax"))
    ap.add_argument("--models", default="*", help="fnmatch pattern over zoo tags")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--disp-range", type=int, nargs=2, default=(-64, 64), help="SGBM search range")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dataset = rsadapt.load_dataset(f"us3d:{args.data}")
    samples = [dataset[i] for i in range(len(dataset))]
    rows = []

    acc, seconds = MetricAccumulator(), 0.0
    for s in samples:
        bit_depth = int(s["meta"].get("bit_depth", 8))
        l8, r8 = to_gray_u8(s["left"], bit_depth), to_gray_u8(s["right"], bit_depth)
        t0 = time.perf_counter()
        pred = sgbm_disparity(l8, r8, *args.disp_range)
        seconds += time.perf_counter() - t0
        acc.update(pred, s["disp"][0].numpy(), image_id=s["meta"]["id"])
    rows.append(("opencv-sgbm (HH)", acc.result(), seconds / len(samples)))

    for tag in [t for t in zoo.list_tags() if fnmatch.fnmatchcase(t, args.models)]:
        model = zoo.load_model(tag, pretrained=True).eval()
        acc, seconds = MetricAccumulator(), 0.0
        with torch.inference_mode():
            for s in samples:
                t0 = time.perf_counter()
                pred = model(s["left"][None], s["right"][None]).disparity[0, 0].numpy()
                seconds += time.perf_counter() - t0
                acc.update(pred, s["disp"][0].numpy(), image_id=s["meta"]["id"])
        rows.append((tag, acc.result(), seconds / len(samples)))

    base = rows[0][1]["pixel"]["epe"]
    print(f"US3D tiles: {len(samples)} from {args.data}; threads={args.threads}; pixel-weighted")
    print(f"{'method':<26} {'EPE':>7} {'D1>3px':>8} {'D1(3px&5%)':>11} {'s/tile':>8} {'EPE/SGBM':>9}")
    for name, res, sec in rows:
        px = res["pixel"]
        print(f"{name:<26} {px['epe']:7.3f} {100 * px['d1_abs3']:7.2f}% {100 * px['d1']:10.2f}% {sec:8.2f} "
              f"{px['epe'] / base:9.2f}")


if __name__ == "__main__":
    main()
