"""CPU training-step benchmark: seconds per optimiser step, and per megapixel of batch, for each
architecture and training manner.

One step = the manner's loss (``rsadapt.losses.build_loss(manner, arch=...)``, which runs every forward
pass it needs: both views for the unsupervised ones) + backward + an Adam update, on a batch of real
synthetic pairs (``synth:`` generator, ground truth present so the supervised loss has something to
fit). The figure is the median over ``--steps`` timed steps after ``--warmup`` untimed ones.

    python benchmarks/bench_train.py                         # lite + tiny of every family, 2 × 128²
    python benchmarks/bench_train.py --archs 'hmsmnet*' --size 96 --steps 3 --threads 1
    python benchmarks/bench_train.py --json train.json

``s/Mpx`` is step seconds divided by the batch's megapixels (batch × size², one view): compare archs
with it, multiply by a recipe's pixels per epoch to plan a run.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import statistics
import sys
import time

DEFAULT_ARCHS = "*_lite,*_tiny"
ATTENTION_ARCHS = ("pasmnet",)  # unsupervised_attention needs the parallax-attention maps


def manners_for(arch: str, wanted: list[str]) -> list[str]:
    family = arch.split("_")[0]
    return [m for m in wanted if m != "unsupervised_attention" or family in ATTENTION_ARCHS]


def make_batch(batch: int, size: int, disp_range, seed: int):
    import torch

    import rsadapt

    dmin, dmax = disp_range
    spec = f"synth:us-suburban+wv3:{batch}:{seed}?size={size}"
    data = rsadapt.load_dataset(spec)
    samples = [data[i] for i in range(batch)]
    out = {k: torch.stack([s[k] for s in samples]) for k in ("left", "right", "disp", "valid")}
    inside = (out["disp"] >= dmin) & (out["disp"] < dmax)
    out["valid"] = out["valid"] & inside  # the supervised loss fits only pixels the network can reach
    return out


def bench_one(arch: str, manner: str, batch_data: dict, disp_range, steps: int, warmup: int, lr: float) -> dict:
    import torch

    import rsadapt
    from rsadapt.losses import build_loss

    torch.manual_seed(0)
    in_chans = batch_data["left"].shape[1]
    # by name: the adapter builds the network and shifts the right view for positive-only archs
    model = rsadapt.adapt(arch, disp_range=disp_range, normalization="image", in_chans=in_chans).train()
    loss_fn = build_loss(manner, arch=arch)
    optim = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    times, losses = [], []
    for i in range(warmup + steps):
        start = time.perf_counter()
        optim.zero_grad(set_to_none=True)
        result = loss_fn(model, batch_data)
        result.total.backward()
        optim.step()
        elapsed = time.perf_counter() - start
        if i >= warmup:
            times.append(elapsed)
            losses.append(float(result.total.detach()))
    b, _, h, w = batch_data["left"].shape
    mpx = b * h * w / 1e6
    step_s = statistics.median(times)
    return {"arch": arch, "manner": manner, "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
            "batch": b, "size": [h, w], "step_s": step_s, "s_per_mpx": step_s / mpx,
            "first_loss": losses[0], "last_loss": losses[-1]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--archs", default=DEFAULT_ARCHS,
                        help=f"comma-separated fnmatch patterns over registered archs (default {DEFAULT_ARCHS})")
    parser.add_argument("--manners", default="supervised,unsupervised,unsupervised_attention",
                        help="training manners (unsupervised_attention runs only for pasmnet*)")
    parser.add_argument("--size", type=int, default=128, help="square crop size in px (default 128)")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--disp-range", type=int, nargs=2, default=(-32, 32), metavar=("DMIN", "DMAX"))
    parser.add_argument("--steps", type=int, default=3, help="timed steps (median reported)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--json", metavar="OUT", help="also write the rows as JSON")
    args = parser.parse_args(argv)

    import torch

    import rsadapt

    if args.threads:
        torch.set_num_threads(args.threads)
    patterns = [p.strip() for p in args.archs.split(",") if p.strip()]
    archs = [a for a in rsadapt.list_models() if any(fnmatch.fnmatch(a, p) for p in patterns)]
    if not archs:
        print(f"no registered architecture matches {args.archs!r} (have: {', '.join(rsadapt.list_models())})",
              file=sys.stderr)
        return 2
    wanted = [m.strip() for m in args.manners.split(",") if m.strip()]
    disp_range = tuple(args.disp_range)
    batch_data = make_batch(args.batch, args.size, disp_range, seed=0)
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch {args.batch} × {args.size}², "
          f"range [{disp_range[0]}, {disp_range[1]}), Adam, median of {args.steps} step(s) after {args.warmup} warm-up")
    header = f"{'arch':<16} {'manner':<23} {'params':>8} {'s/step':>8} {'s/Mpx':>8} {'loss first→last':>20}"
    print(header)
    print("-" * len(header))
    rows = []
    for arch in archs:
        for manner in manners_for(arch, wanted):
            row = bench_one(arch, manner, batch_data, disp_range, args.steps, args.warmup, args.lr)
            rows.append(row)
            print(f"{arch:<16} {manner:<23} {row['params_m']:>7.2f}M {row['step_s']:>8.3f} {row['s_per_mpx']:>8.2f} "
                  f"{row['first_loss']:>9.3f}→{row['last_loss']:<9.3f}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
