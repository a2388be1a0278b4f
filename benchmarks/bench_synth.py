"""Synthetic pair generation speed on ONE core (wall and process CPU time per 512² pair).

    OMP_NUM_THREADS=1 python benchmarks/bench_synth.py [--size 512] [--n 6]

The machine may be shared: the CPU time per pair is the figure that does not depend on other load.
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402

from rsadapt.data.synth import REGIONS, generate_pair  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--n", type=int, default=6, help="pairs per region")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    generate_pair("us-suburban", None, args.size, 0)  # warm-up (imports, allocator)
    print(f"{'region+sensor':<24} {'wall s/pair':>11} {'cpu s/pair':>10} {'pairs/s (cpu)':>13}")
    total_cpu = 0.0
    for region in REGIONS:
        wall, cpu = time.perf_counter(), time.process_time()
        for seed in range(args.n):
            pair = generate_pair(region, None, args.size, seed)
        wall, cpu = (time.perf_counter() - wall) / args.n, (time.process_time() - cpu) / args.n
        total_cpu += cpu
        print(f"{region + '+' + pair.sensor.name:<24} {wall:>11.3f} {cpu:>10.3f} {1 / cpu:>13.2f}")
    mean = total_cpu / len(REGIONS)
    print(f"{'mean':<24} {'':>11} {mean:>10.3f} {1 / mean:>13.2f}   ({args.size}x{args.size}, one core)")


if __name__ == "__main__":
    main()
