"""What a dataset holds, per sample and per domain (city + sensor): the report ``rsadapt inspect`` prints."""
from __future__ import annotations

import math
import warnings
from typing import Any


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
    """Pixel-weighted valid fraction and disparity bounds per (city, sensor)."""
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


def inspect_dataset(spec: str, limit: int | None = None) -> dict[str, Any]:
    """The report for the first ``limit`` samples (all by default) of the dataset ``spec``; samples that
    hold no data at all are listed under ``warnings`` (training and evaluation skip them)."""
    from .spec import open_spec

    ds = open_spec(spec)
    n = len(ds) if limit is None else min(limit, len(ds))
    rows = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i in range(n):
            rows.append(describe_sample(ds.load_raw(i)))
            if rows[-1]["valid_fraction"] == 0:
                warnings.warn(f"sample {rows[-1]['id']} is entirely nodata; training/evaluation skip it", stacklevel=2)
    return {"spec": spec, "kind": ds.kind, "samples": len(ds), "inspected": n,
            "has_disparity": ds.has_disparity, "nodata": ds.nodata, "per_sample": rows,
            "per_domain": summarise(rows), "warnings": [str(w.message) for w in caught]}
