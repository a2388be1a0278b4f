"""Eval timings of the PASMNet variants: ``python benchmarks/bench_pasmnet.py [--threads 2]``.

Prints, per variant and size, the fastest of ``--repeat`` timed forward passes (after one warm-up;
the least disturbed by other processes on a shared machine) under ``torch.inference_mode`` with
``disp_range=(-64, 64)``, and the peak resident memory of the process.
"""
from __future__ import annotations

import argparse
import resource
import time

import torch

import rsadapt


def time_forward(model, size: int, repeat: int) -> tuple[float, float]:
    """(fastest wall seconds, CPU seconds of that call summed over threads)."""
    left, right = torch.randn(1, model.in_chans, size, size), torch.randn(1, model.in_chans, size, size)
    with torch.inference_mode():
        model(left, right)
        times = []
        for _ in range(repeat):
            start, cpu = time.perf_counter(), time.process_time()
            model(left, right)
            times.append((time.perf_counter() - start, time.process_time() - cpu))
    return min(times)


def contiguous_layout(model):
    """A copy with NCHW-contiguous weights (the layout of the original code) for an A/B timing."""
    import copy

    twin = copy.deepcopy(model)
    for p in twin.parameters():
        p.data = p.data.contiguous()
    return twin


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--compare-layout", action="store_true",
                        help="also time NCHW-contiguous weights (the original layout) for comparison")
    parser.add_argument("--variants", nargs="+", default=["pasmnet", "pasmnet_lite", "pasmnet_tiny"])
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"threads={args.threads}  torch {torch.__version__}")
    print(f"{'variant':14s} {'params':>10s} " + " ".join(f"{s}² wall / cpu [s]".rjust(21) for s in args.sizes))
    for name in args.variants:
        model = rsadapt.create_model(name, disp_range=(-64, 64)).eval()
        n = sum(p.numel() for p in model.parameters())
        rows = [(name, model)] + ([(name + "[nchw]", contiguous_layout(model))] if args.compare_layout else [])
        for label, net in rows:
            secs = [time_forward(net, s, args.repeat) for s in args.sizes]
            peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"{label:14s} {n:10,d} " + " ".join(f"{w:10.3f} /{c:7.3f}  " for w, c in secs)
                  + f" peak RSS {peak_mib:.0f} MiB")


if __name__ == "__main__":
    main()
