"""The CPU inference rewrites of the CFNet and HMSMNet plugins, each against the path it replaced, on
the shapes of a 512² forward pass (batch 1, default widths).

Each row: the replaced path, the rewrite, both in ms (fastest of ``--runs``), the speed-up and the
largest difference between their outputs. The replaced paths are the plugins' own slow paths (taken with
autograd on, or PyTorch's conv for the heads), fed tensors that do not require grad:

- CFNet cascade volume (1/2 and 1/4 levels) and fused volume (1/8): grid sample / shifted 5-D product,
  concatenation → row gathers and a group-mean matrix product, written channels-last;
- CFNet upconv (nearest ×2 + 3×3 conv + BN + Mish) → four 2×2 phase kernels on the coarse map;
- one-output 3D cost heads (HMSMNet regressions, CFNet classifiers) → per-plane 2D taps;
- HMSMNet attention fusion → broadcast over 2×2×2 blocks, no upsampled volume;
- DSMNet (the Keras port, 1024² forward shapes): Keras-'same' stride-2 transposed 3D conv + BN + LeakyReLU
  (oneDNN's deconvolution) → one oneDNN conv per output phase; its (1, 3, 3) 3D convs → 2D convs over the
  volume's planes;
- StereoNet's full-resolution residual block and DSMNet's factorized 3D conv at inference: fresh output
  maps (each above glibc's 32 MB mmap limit, so its pages are faulted in and cleared every call) →
  outputs summed into the consumed input and a reused zeroed buffer (oneDNN's in-place sum).

    python benchmarks/bench_parts.py --threads 2
"""
from __future__ import annotations

import argparse
import time

import torch


def best_ms(fn, runs: int):
    out, best = None, float("inf")
    for _ in range(runs):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best * 1e3, out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from rsadapt_cfnet import cost
    from rsadapt_cfnet.blocks import _upconv
    from rsadapt_hmsmnet.blocks import AttentionFusion, fused_conv

    from rsadapt.nn import fastpath, single_output_conv3d
    from rsadapt.nn.tf_ops import Conv3dSame

    g = torch.Generator().manual_seed(0)

    def rand(*shape, layout=torch.contiguous_format):
        return torch.randn(*shape, generator=g).contiguous(memory_format=layout)

    def slow(fn):  # the plugins take their replaced paths with autograd on
        def run():
            with torch.enable_grad():
                return fn()
        return run

    def fast(fn):
        def run():
            with torch.inference_mode():
                return fn()
        return run

    def both(fn):
        return slow(fn), fast(fn)

    rows = []
    for name, level, c, cc, groups, size, n in (("cascade volume 1/2", 2, 80, 6, 20, 256, 12),
                                                 ("cascade volume 1/4", 3, 160, 12, 40, 128, 16)):
        left = {f"gw{level}": rand(1, c, size, size), f"concat{level}": rand(1, cc, size, size)}
        right = {f"gw{level}": rand(1, c, size, size), f"concat{level}": rand(1, cc, size, size)}
        samples = torch.randint(0, 96 // 2 ** (level - 2), (1, n, size, size), generator=g).float()
        rows.append((f"CFNet {name}", *both(lambda left=left, right=right, level=level, samples=samples, groups=groups:
                                            cost.cascade_volume(left, right, level, samples, groups, bilinear=False))))
    left = {"gw4": rand(1, 160, 64, 64), "concat4": rand(1, 12, 64, 64)}
    right = {"gw4": rand(1, 160, 64, 64), "concat4": rand(1, 12, 64, 64)}
    rows.append(("CFNet fused volume 1/8", *both(lambda: cost.fused_volume(left, right, 4, 0, 24, 40))))
    up = _upconv(128, 64).eval()
    x = rand(2, 128, 128, 128, layout=torch.channels_last)
    rows.append(("CFNet upconv3 (2×128×128² → 64)", *both(lambda: up(x))))
    for ch in (8, 16):
        head = torch.nn.Conv3d(ch, 1, 3, padding=1)
        volume = rand(1, ch, 32, 128, 128, layout=torch.channels_last_3d)
        rows.append((f"one-output head, {ch}×32×128² volume",
                     fast(lambda head=head, volume=volume: fused_conv(volume, head, head.weight, head.bias, None, 0.0)),
                     fast(lambda head=head, volume=volume: single_output_conv3d(volume, head.weight, head.bias,
                                                                                (1, 1, 1)))))
    for ch in (8, 16):
        fusion = AttentionFusion(ch)
        coarse = rand(1, ch, 16, 64, 64, layout=torch.channels_last_3d)
        fine = rand(1, ch, 32, 128, 128, layout=torch.channels_last_3d)
        rows.append((f"HMSMNet attention fusion, {ch} ch, 1/4",
                     *both(lambda fusion=fusion, coarse=coarse, fine=fine: fusion(coarse, fine))))
    for cin, cout, d, hw in ((64, 32, 8, 64), (32, 16, 16, 128)):  # DSMNet conv10 / conv12 at 1024²
        weight = rand(cin, cout, 3, 3, 3)
        bias = rand(cout)
        vol = rand(1, cin, d, hw, hw, layout=torch.channels_last_3d)

        def deconv(vol=vol, weight=weight, bias=bias, d=d, hw=hw):
            with torch.inference_mode():
                full = fastpath.conv_transpose_pointwise(vol, weight, bias, [0] * 3, [0] * 3, [2] * 3, [1] * 3, 1,
                                                         "leaky", 0.3)
                return full[:, :, :2 * d, :2 * hw, :2 * hw]

        rows.append((f"DSMNet transposed conv {cin}→{cout}, {d}×{hw}²", deconv,
                     fast(lambda vol=vol, weight=weight, bias=bias: fastpath.transpose_same_subpixel(
                         vol, weight, bias, (3, 3, 3), (2, 2, 2), "leaky", 0.3))))
    for c, d, hw in ((16, 32, 256), (32, 16, 128)):  # DSMNet agg_high (1, 3, 3) convs at 1024²
        conv = Conv3dSame(c, c, (1, 3, 3), bias=False)
        weight = conv.weight.detach().contiguous(memory_format=torch.channels_last_3d)
        bias = rand(c)
        vol = rand(1, c, d, hw, hw, layout=torch.channels_last_3d)
        rows.append((f"DSMNet (1,3,3) conv, {c} ch, {d}×{hw}²",
                     fast(lambda vol=vol, weight=weight, bias=bias: fastpath.conv_pointwise(
                         vol, weight, bias, [0, 1, 1], [1] * 3, [1] * 3, 1, "leaky", 0.3)),
                     fast(lambda vol=vol, conv=conv, weight=weight, bias=bias: fastpath.fused_conv(
                         vol, conv, weight, bias, "leaky", 0.3))))
    # Buffers reused instead of fresh maps (> 32 MB: glibc mmaps each anew and the OS faults in its pages)
    from rsadapt_dsmnet.blocks import factorized_conv3d
    from rsadapt_stereonet.blocks import ResidualBlock

    block = ResidualBlock(32, 1).eval()
    fmap = rand(1, 32, 1024, 1024, layout=torch.channels_last)
    buf, pool = torch.empty_like(fmap), fastpath.BufferPool()
    rows.append(("StereoNet residual block, 32 ch, 1024²",
                 fast(lambda: block(buf.copy_(fmap))),
                 fast(lambda: block(buf.copy_(fmap), consume=True, pool=pool))))
    fconv = factorized_conv3d(16, 16).eval()
    vol = rand(1, 16, 32, 256, 256, layout=torch.channels_last_3d)
    vbuf = torch.empty_like(vol)
    rows.append(("DSMNet factorized conv, 16 ch, 32×256²",
                 fast(lambda: fconv(vbuf.copy_(vol))),
                 fast(lambda: fconv(vbuf.copy_(vol), consume=True, pool=pool))))
    print(f"CPU inference rewrites, {args.threads} thread(s), torch {torch.__version__}, best of {args.runs}")
    print(f"{'part':42s} {'replaced ms':>11s} {'now ms':>8s} {'speed-up':>9s} {'max |Δ|':>9s}")
    for name, before, after in rows:
        t0, ref = best_ms(before, args.runs)
        t1, out = best_ms(after, args.runs)
        diff = float((out.detach().float() - ref.detach().float()).abs().max())
        print(f"{name:42s} {t0:11.1f} {t1:8.1f} {t0 / t1:8.2f}× {diff:9.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
