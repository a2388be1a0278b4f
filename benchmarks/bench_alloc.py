"""What fresh memory costs a CPU forward: page faults, system time and resident memory per model.

    python benchmarks/bench_alloc.py [--models stereonet dsmnet densemapnet] [--size 1024] [--threads 2]

glibc serves every block above 32 MB with a new ``mmap`` and gives it back on free, so a layer whose
output is larger (a 1024² map of 32 channels is 128 MB) gets fresh pages each call, which the kernel
faults in and clears. Each model runs in its own process, twice:

- ``default``: the allocator as it is;
- ``keep``: glibc told never to ``mmap`` and never to trim (``mallopt(M_MMAP_MAX, 0)``,
  ``M_TRIM_THRESHOLD`` at its maximum, one arena), so freed blocks are reused: the cost of the fresh
  pages, measured by removing it — at the price of the memory it keeps.

Printed per model and mode, the median over ``--runs`` forwards after a warm-up: wall seconds, system
CPU seconds and minor page faults per forward, and the process's resident peak. Random weights and
inputs (the time does not depend on them).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys


def worker(args) -> None:
    import ctypes
    import resource
    import statistics
    import time

    if args.mode == "keep":
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8
        if not (libc.mallopt(M_MMAP_MAX, 0) and libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1)
                and libc.mallopt(M_ARENA_MAX, 1)):
            raise SystemExit("bench_alloc: mallopt refused a setting (not glibc?)")
    import torch

    import rsadapt

    torch.set_num_threads(args.threads)
    model = rsadapt.create_model(args.worker).eval()
    left, right = torch.rand(1, 3, args.size, args.size), torch.rand(1, 3, args.size, args.size)
    rows = []
    with torch.inference_mode():
        model(left, right)
        for _ in range(args.runs):
            r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
            model(left, right)
            wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
            rows.append((wall, r1.ru_stime - r0.ru_stime, r1.ru_minflt - r0.ru_minflt))
    med = [statistics.median(r[i] for r in rows) for i in range(3)]
    print(json.dumps(dict(wall=med[0], sys=med[1], faults=med[2],
                          peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["stereonet", "dsmnet", "densemapnet"])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--mode", choices=("default", "keep"), default="default", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return 0
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    print(f"{args.size}², {args.threads} threads, median of {args.runs} forwards after a warm-up")
    print(f"{'model':12s} {'allocator':9s} {'wall s':>7s} {'sys s':>6s} {'faults':>8s} {'peak MB':>8s}")
    for name in args.models:
        for mode in ("default", "keep"):
            cmd = [sys.executable, __file__, "--worker", name, "--mode", mode, "--size", str(args.size),
                   "--threads", str(args.threads), "--runs", str(args.runs)]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                print(f"bench_alloc: {name} ({mode}) failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                return 1
            r = json.loads(done.stdout.strip().splitlines()[-1])
            print(f"{name:12s} {mode:9s} {r['wall']:7.2f} {r['sys']:6.2f} {r['faults']:8.0f} {r['peak_mb']:8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
