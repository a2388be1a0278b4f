"""``rsadapt inspect SPEC``: what a dataset holds, per sample and per domain (the report is
:func:`rsadapt.data.inspect.inspect_dataset`; this module only prints it)."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("inspect", help="counts, sizes, bands, disparity range and valid fraction of a dataset")
    p.add_argument("spec", help="dataset spec, e.g. us3d:PATH or synth:us-suburban:8")
    p.add_argument("--limit", type=int, default=None, help="inspect only the first N samples")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.inspect import inspect_dataset

    report = inspect_dataset(args.spec, args.limit)
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    print(f"{args.spec}: {report['samples']} samples ({report['kind']}), "
          f"disparity: {'yes' if report['has_disparity'] else 'no'}, nodata: {report['nodata']}")
    print(f"{'id':<24} {'city':<14} {'sensor':<12} {'size':>9} {'bands':>5} {'dtype':>7} {'bits':>4} "
          f"{'valid':>6} {'disp range':>16} {'neg':>5}")
    for r in report["per_sample"]:
        rng = f"[{r['disp_min']:.1f}, {r['disp_max']:.1f}]" if "disp_min" in r else "-"
        neg = f"{r['negative_fraction']:.2f}" if "negative_fraction" in r else "-"
        print(f"{r['id']:<24} {r['city']:<14} {r['sensor']:<12} {r['width']:>4}x{r['height']:<4} {r['bands']:>5} "
              f"{r['dtype']:>7} {r['bit_depth']:>4} {r['valid_fraction']:>6.3f} {rng:>16} {neg:>5}")
    print("per city/sensor:")
    for g in report["per_domain"]:
        rng = f"[{g['disp_min']:.1f}, {g['disp_max']:.1f}]" if "disp_min" in g else "-"
        print(f"  {g['city']:<14} {g['sensor']:<12} samples={g['samples']:<4} valid={g['valid_fraction']:.3f} disp={rng}")
    import sys

    for w in report["warnings"]:
        print(f"rsadapt: warning: {w}", file=sys.stderr)
    return 0
