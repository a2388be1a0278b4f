"""CPU inference benchmark of every registered architecture and variant.

Prints, per (arch, size): parameters, median inference seconds (eval, ``torch.inference_mode``, after
warm-up), megapixels per second, GFLOP of one forward and GFLOP/s, and peak memory of the forward
pass. Each configuration runs in a fresh subprocess so that the peak resident set (``VmHWM`` of
/proc/self/status) is its own: peak = VmHWM after the runs − VmRSS before the first forward (model and
inputs already allocated). FLOPs are those of the convolutions and matrix products, counted by
``torch.utils.flop_counter.FlopCounterMode`` in one extra, untimed forward after the timed ones
(the oneDNN convolution ops the plugins call directly are given the same formula as ``aten.convolution``;
a multiply-add is 2 FLOPs).

    python benchmarks/bench_models.py --threads 2 --sizes 256 512 --archs 'hmsmnet*'
    python benchmarks/bench_models.py --quick            # 256² only, one timed run
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import os
import statistics
import subprocess
import sys
import time


def proc_status_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def bench_range(caps, requested):
    """The requested range, or the arch's default; positive-only archs get a range of the same width
    starting at 0 (what the adapter would run them with)."""
    dmin, dmax = requested or caps.default_range
    return (0, dmax - dmin) if (dmin < 0 and not caps.signed_range) else (dmin, dmax)


_REGISTERED = []


def register_onednn_flop_formulas() -> None:
    """FlopCounterMode knows ``aten.convolution``; the plugins' inference paths call oneDNN's conv ops
    directly (plain, fused with a pointwise op or a residual sum, transposed): count them alike."""
    if _REGISTERED:
        return
    import torch
    from torch.utils.flop_counter import conv_flop_count, register_flop_formula

    def plain(x, w, *args, out_shape=None, **kwargs):
        return conv_flop_count(list(x), list(w), list(out_shape))

    def pointwise(x, second, third, *args, out_shape=None, **kwargs):
        # .default(x, weight, bias, …); .binary(x, other, weight, bias, …): the weight has x's rank
        weight = third if third is not None and len(third) == len(x) else second
        return conv_flop_count(list(x), list(weight), list(out_shape))

    def transposed(x, w, *args, out_shape=None, **kwargs):
        return conv_flop_count(list(x), list(w), list(out_shape), transposed=True)

    ops = torch.ops
    register_flop_formula(ops.aten.mkldnn_convolution)(plain)
    register_flop_formula(ops.mkldnn._convolution_pointwise)(pointwise)
    register_flop_formula(ops.mkldnn._convolution_transpose_pointwise)(transposed)
    _REGISTERED.append(True)


def count_flops(model, left, right) -> int:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    register_onednn_flop_formulas()
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(left, right)
    return counter.get_total_flops()


def worker(args) -> None:
    import torch

    import rsadapt
    from rsadapt.resolver import parse

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if parse(args.worker).kind != "arch":  # a zoo model: the adapted network with its weights, fed raw 8-bit values
        model = rsadapt.create_model(args.worker, pretrained=True).eval()
        disp_range = tuple(model.disp_range)
        in_chans = model.in_chans
        left = torch.rand(1, in_chans, args.size, args.size) * 255
    else:
        entry = rsadapt.model_entry(args.worker)
        disp_range = bench_range(entry.capabilities, args.disp_range)
        model = rsadapt.create_model(args.worker, disp_range=disp_range, in_chans=args.in_chans).eval()
        left = torch.randn(1, args.in_chans, args.size, args.size)
    params = sum(p.numel() for p in model.parameters())
    right = torch.roll(left, shifts=-4, dims=3)
    rss_before = proc_status_kib("VmRSS")
    times = []
    with torch.inference_mode():
        for i in range(args.warmup + args.runs):
            start = time.perf_counter()
            out = model(left, right)
            elapsed = time.perf_counter() - start
            if i >= args.warmup:
                times.append(elapsed)
    assert out.disparity.shape[-2:] == (args.size, args.size)
    peak = proc_status_kib("VmHWM")
    flops = count_flops(model, left, right)
    print(json.dumps({"arch": args.worker, "size": args.size, "params": params, "disp_range": list(disp_range),
                      "seconds": statistics.median(times), "peak_mib": max(peak - rss_before, 0) / 1024,
                      "gflop": flops / 1e9, "gflop_per_s": flops / 1e9 / statistics.median(times)}))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512], help="square input sizes")
    parser.add_argument("--archs", default="*", help="fnmatch pattern over rsadapt.list_models()")
    parser.add_argument("--disp-range", type=int, nargs=2, metavar=("DMIN", "DMAX"), default=None,
                        help="disparity range (default: each arch's default_range)")
    parser.add_argument("--in-chans", type=int, default=3)
    parser.add_argument("--runs", type=int, default=3, help="timed runs (median reported)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="256² only, one warm-up and one timed run")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per configuration")
    parser.add_argument("--json", action="store_true", help="print JSON rows instead of a table")
    parser.add_argument("--zoo", action="store_true",
                        help="benchmark the zoo models (--archs matches their tags) instead of bare architectures")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    if args.quick:
        args.sizes, args.runs, args.warmup = [256], 1, 1

    import rsadapt

    pool = rsadapt.list_models(pretrained=True) if args.zoo else rsadapt.list_models()
    names = [n for n in pool if fnmatch.fnmatchcase(n, args.archs)]
    if not names:
        print(f"no registered model matches {args.archs!r}", file=sys.stderr)
        return 2
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    rows = []
    if not args.json:
        print(f"# CPU, {args.threads} thread(s), torch inference_mode, median of {args.runs} run(s) "
              f"after {args.warmup} warm-up; peak = VmHWM − VmRSS before the forward")
        print(f"{'arch':<20} {'params':>9} {'range':<12} {'size':>5} {'seconds':>9} {'Mpx/s':>7} {'GFLOP':>7} "
              f"{'GFLOP/s':>7} {'peak MiB':>9}")
    for name in names:
        for size in args.sizes:
            cmd = [sys.executable, __file__, "--worker", name, "--size", str(size), "--threads", str(args.threads),
                   "--in-chans", str(args.in_chans), "--runs", str(args.runs), "--warmup", str(args.warmup)]
            if args.disp_range:
                cmd += ["--disp-range", *map(str, args.disp_range)]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=args.timeout)
            except subprocess.TimeoutExpired:
                print(f"{name:<20} {'':>9} {'':<12} {size:>5}   timeout after {args.timeout:.0f} s")
                continue
            if proc.returncode != 0:
                reason = (proc.stderr.strip().splitlines() or ["?"])[-1]
                print(f"{name:<20} {'':>9} {'':<12} {size:>5}   failed: {reason}")
                continue
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            row["mpx_per_s"] = size * size / 1e6 / row["seconds"]
            rows.append(row)
            if not args.json:
                rng = f"[{row['disp_range'][0]},{row['disp_range'][1]})"
                print(f"{name:<20} {row['params'] / 1e6:>8.2f}M {rng:<12} {size:>5} {row['seconds']:>9.3f} "
                      f"{row['mpx_per_s']:>7.3f} {row['gflop']:>7.1f} {row['gflop_per_s']:>7.1f} "
                      f"{row['peak_mib']:>9.0f}", flush=True)
    if args.json:
        print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
