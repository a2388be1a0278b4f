"""``rsadapt stats SPEC [--out stats.json]``: per-band statistics of a dataset (for normalisation)."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("stats", help="per-band mean/std of a dataset's valid pixels (for --stats)")
    p.add_argument("spec", help="dataset spec, e.g. us3d:../data/us3d")
    p.add_argument("--out", help="write stats.json here")
    p.add_argument("--nodata", type=float, default=None, help="image nodata value to exclude (besides black borders)")
    p.add_argument("--max-samples", type=int, default=None, help="use only the first N pairs")
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar (shown when stderr is a terminal)")
    p.add_argument("--no-progress", action="store_true", help="deprecated alias of --quiet")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..adapter import compute_stats
    from ..api import load_dataset

    from .common import deprecated_alias, show_progress

    if args.no_progress:
        deprecated_alias("stats --no-progress", "--quiet")
    dataset = load_dataset(args.spec)
    stats = compute_stats(dataset, nodata=args.nodata, max_samples=args.max_samples,
                          progress=show_progress(args.quiet or args.no_progress), source=args.spec)
    if args.out:
        stats.save(args.out)
    if args.json:
        print(json.dumps(stats.to_dict(), indent=2))
    else:
        print(f"{args.spec}: {stats.n_images} images, {stats.bands} bands, {stats.bit_depth}-bit")
        print(f"{'band':>4} {'mean':>10} {'std':>10} {'min':>8} {'max':>8} {'pixels':>12}")
        for b in range(stats.bands):
            print(f"{b:>4} {stats.mean[b]:>10.3f} {stats.std[b]:>10.3f} {stats.minimum[b]:>8.1f} "
                  f"{stats.maximum[b]:>8.1f} {stats.count[b]:>12}")
        if args.out:
            print(f"wrote {args.out}")
    return 0
