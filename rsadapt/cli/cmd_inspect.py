"""``rsadapt inspect SPEC``: what a dataset holds, per sample and per domain (city + sensor)."""
from __future__ import annotations

import json
import math


def register(sub) -> None:
    p = sub.add_parser("inspect", help="counts, sizes, bands, disparity range and valid fraction of a dataset")
    p.add_argument("spec", help="dataset spec, e.g. us3d:PATH or synth:us-suburban:8")
    p.add_argument("--limit", type=int, default=None, help="inspect only the first N samples")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def describe_sample(sample: dict) -> dict:
    meta = sample["meta"]
    _, h, w = sample["left"].shape
    row = {"id": meta["id"], "city": meta["city"], "sensor": meta["sensor"], "width": int(w), "height": int(h),
           "bands": int(sample["left"].shape[0]), "dtype": meta.get("dtype", ""), "bit_depth": meta["bit_depth"],
           "valid_fraction": float(sample["valid"].float().mean())}
    if "disp" in sample:
        d = sample["disp"][sample["valid"]]
        row.update(disp_min=float(d.min()) if d.numel() else math.nan,
                   disp_max=float(d.max()) if d.numel() else math.nan,
                   negative_fraction=float((d < 0).float().mean()) if d.numel() else math.nan)
    if "occlusion" in sample:
        row["occluded_fraction"] = float(sample["occlusion"].float().mean())
    return row


def summarise(rows: list[dict]) -> list[dict]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["city"], r["sensor"]), []).append(r)
    out = []
    for (city, sensor), rs in sorted(groups.items()):
        pixels = sum(r["width"] * r["height"] for r in rs)
        g = {"city": city, "sensor": sensor, "samples": len(rs),
             "valid_fraction": sum(r["valid_fraction"] * r["width"] * r["height"] for r in rs) / pixels}
        finite = [r for r in rs if "disp_min" in r and math.isfinite(r["disp_min"])]
        if finite:
            g["disp_min"] = min(r["disp_min"] for r in finite)
            g["disp_max"] = max(r["disp_max"] for r in finite)
        out.append(g)
    return out


def run(args) -> int:
    import warnings

    from ..api import load_dataset

    ds = load_dataset(args.spec)
    n = len(ds) if args.limit is None else min(args.limit, len(ds))
    rows = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i in range(n):
            rows.append(describe_sample(ds.load_raw(i)))
            if rows[-1]["valid_fraction"] == 0:
                warnings.warn(f"sample {rows[-1]['id']} is entirely nodata; training/evaluation skip it")
    report = {"spec": args.spec, "kind": ds.kind, "samples": len(ds), "inspected": n,
              "has_disparity": ds.has_disparity, "nodata": ds.nodata, "per_sample": rows,
              "per_domain": summarise(rows), "warnings": [str(w.message) for w in caught]}
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    print(f"{args.spec}: {len(ds)} samples ({ds.kind}), disparity: {'yes' if ds.has_disparity else 'no'}, "
          f"nodata: {ds.nodata}")
    print(f"{'id':<24} {'city':<14} {'sensor':<12} {'size':>9} {'bands':>5} {'dtype':>7} {'bits':>4} "
          f"{'valid':>6} {'disp range':>16} {'neg':>5}")
    for r in rows:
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
