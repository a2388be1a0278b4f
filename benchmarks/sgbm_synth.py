"""How matchable generated pairs are: OpenCV SGBM (MODE_HH) EPE against a zero prediction, per region.

    OMP_NUM_THREADS=1 python benchmarks/sgbm_synth.py [--size 256] [--n 3]
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from rsadapt.data.synth import REGIONS, generate_pair


def sgbm_epe(pair) -> tuple[float, float, float]:
    gray = [v.mean(-1) if v.shape[2] > 1 else v[..., 0] for v in (pair.left, pair.right)]
    peak = 2.0 ** pair.sensor.bit_depth - 1
    left, right = (np.clip(g / peak * 255, 0, 255).astype(np.uint8) for g in gray)
    dmin = int(np.floor(pair.disp.min()))
    ndisp = int(np.ceil((pair.disp.max() - dmin + 1) / 16)) * 16
    sgbm = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=ndisp, blockSize=5, P1=200, P2=800,
                                 uniquenessRatio=5, mode=cv2.STEREO_SGBM_MODE_HH)
    pred = sgbm.compute(left, right).astype(np.float32) / 16
    ok = pred >= dmin
    return float(np.abs(pred - pair.disp)[ok].mean()), float(np.abs(pair.disp)[ok].mean()), float(ok.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--n", type=int, default=3)
    parser.add_argument("--sensor", default="wv3")
    args = parser.parse_args()
    print(f"{'region':<14} {'SGBM EPE':>9} {'zero EPE':>9} {'SGBM density':>12}")
    for region in REGIONS:
        rows = np.array([sgbm_epe(generate_pair(region, args.sensor, args.size, seed)) for seed in range(args.n)])
        print(f"{region:<14} {rows[:, 0].mean():>9.2f} {rows[:, 1].mean():>9.2f} {rows[:, 2].mean():>12.0%}")


if __name__ == "__main__":
    main()
