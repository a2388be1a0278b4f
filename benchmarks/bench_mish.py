"""Mish on a CFNet cost-volume-sized tensor: rsadapt's chunked inference path against whole-tensor
passes of the same formula, ``F.mish`` and (where a C++ compiler is present) ``torch.compile`` of
the formula. Prints the fastest of ``--runs`` passes in ms and the largest difference to ``F.mish``.

    python benchmarks/bench_mish.py --threads 2
"""
from __future__ import annotations

import argparse
import shutil
import time

import torch
import torch.nn.functional as F


def formula(x: torch.Tensor) -> torch.Tensor:
    return x - 2 * x / ((1 + torch.exp(x)) ** 2 + 1)


def whole_tensor(x: torch.Tensor) -> torch.Tensor:
    t = torch.exp(x)
    t.add_(1).square_().add_(1)
    return torch.addcdiv(x, x, t, value=-2, out=x)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--shape", type=int, nargs="+", default=[1, 16, 12, 256, 256],
                        help="default: CFNet's 1/2 cascade volume at 512² input")
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--no-compile", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from rsadapt_cfnet.blocks import mish

    base = torch.randn(*args.shape, generator=torch.Generator().manual_seed(0)) * 3
    want = F.mish(base)
    ways = {"rsadapt (chunked)": lambda x: mish(x, inplace=True), "whole-tensor passes": whole_tensor,
            "F.mish": lambda x: F.mish(x, inplace=True)}
    if not args.no_compile and shutil.which("c++"):
        compiled = torch.compile(formula, dynamic=False)
        start = time.perf_counter()
        with torch.inference_mode():
            compiled(base.clone())
        print(f"torch.compile of the formula: first call {time.perf_counter() - start:.1f} s")
        ways["torch.compile (formula)"] = compiled
    print(f"Mish of {tuple(base.shape)} ({base.numel() / 1e6:.1f} M elements), {args.threads} thread(s), "
          f"torch {torch.__version__}, best of {args.runs}")
    print(f"{'way':26s} {'ms':>8s} {'max |Δ| vs F.mish':>18s}")
    with torch.inference_mode():
        for name, fn in ways.items():
            best, out = float("inf"), None
            for _ in range(args.runs):
                x = base.clone()
                start = time.perf_counter()
                out = fn(x)
                best = min(best, time.perf_counter() - start)
            print(f"{name:26s} {best * 1e3:8.2f} {float((out - want).abs().max()):18.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
