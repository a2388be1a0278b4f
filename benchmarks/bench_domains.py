"""Domain shift, measured label-free (issue 22): every zoo model on the study's three axes.

    RSADAPT_ZOO_PATH=<zoo with the imported models> python benchmarks/bench_domains.py \
        [--models TAG,...|all] [--extra NAME=local-dir:DIR,...] [--max-pairs 6] [--crop 512] [--docs]

Domains (../shared/data): **JAX labelled** (the four US3D tiles with LiDAR), **JAX unlabelled** (six
more Jacksonville pairs: same city and sensor), **OMA** (six Omaha pairs: another city), **GF-7** (six
GaoFen-7 single-band uint16 pairs: another sensor and region). Per model and domain: the left-right
consistency CE (px, image-mean over the pairs' centre crops) with recommend's guards (census residual
under the prediction, share of pixels at the range bounds), plus EPE / D1 (> 3 px) where labels exist,
on the same crops. A 3-band 8-bit model serves the 1-band 16-bit GF-7 pairs through its refitted input
convs and, for fixed-statistics normalisations, a percentile stretch to its bit depth
(``rsadapt.adapter.bitdepth``); the GF-7 models read 1 band natively and the US3D pairs through the
same refit (3 → 1 band). Per domain the models are ranked by recommend's combined score (CE relative
to the best, raised by the guards) — the ranking `rsadapt recommend --zoo` prints for that target.

``--docs`` writes the table into docs/accuracy.md between ``<!-- bench_domains:start/end -->``.
Results are cached per (model, domain, settings) under benchmarks/results/domains/.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
CACHE = ROOT / "benchmarks" / "results" / "domains"
DOMAINS = {
    "JAX labelled": f"us3d:{SHARED / 'us3d-jax'}",
    "JAX unlabelled": f"us3d:{SHARED / 'us3d-unlabelled' / 'jax'}?gt=0",
    "OMA": f"us3d:{SHARED / 'us3d-unlabelled' / 'oma'}?gt=0",
    "GF-7": f"folder:{SHARED / 'whu-gf7-unlabelled'}",
}
DEFAULT_MODELS = ("hmsmnet_lite.us3d", "hmsmnet_lite.synth", "cfnet_lite.synth", "pasmnet_lite.synth",
                  "dsmnet.us3d", "stereonet.us3d", "densemapnet.us3d", "dsmnet.gf7", "stereonet.gf7")


def read_pairs(spec: str, max_pairs: int, crop: int) -> list[dict]:
    from rsadapt.api import load_dataset
    from rsadapt.recommend.scores import center_crop

    labelled = "?gt=0" not in spec and not spec.startswith("folder:")
    dataset = load_dataset(spec, gt=labelled)
    out = []
    for i in range(min(len(dataset), max_pairs)):
        s = dataset[i]
        meta = s.get("meta", {})
        item = {"id": str(meta.get("id", i)), "left": center_crop(s["left"], crop), "right": center_crop(s["right"], crop),
                "bits": int(meta.get("bit_depth", 8) or 8)}
        if labelled and "disp" in s:
            item["gt"] = center_crop(s["disp"], crop)[0].numpy()
            item["valid"] = center_crop(s["valid"], crop)[0].numpy() if "valid" in s else None
            item["nodata"] = meta.get("nodata")
        out.append(item)
    return out


def score(model_name: str, model_spec: str, domain: str, pairs: list[dict], key: str) -> dict:
    from rsadapt import zoo
    from rsadapt.metrics import compute_metrics
    from rsadapt.recommend.scores import pair_scores

    cache = CACHE / f"{model_name}__{domain.replace(' ', '_')}__{key}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    bands, bits = int(pairs[0]["left"].shape[0]), pairs[0]["bits"]
    model = zoo.load_model(model_spec, pretrained=True, in_chans=bands, bit_depth=bits).eval()
    rows, t0 = [], time.process_time()
    for p in pairs:
        lb, rb = p["left"][None].float(), p["right"][None].float()
        with torch.inference_mode():  # (the model is loaded outside: its weights must stay normal tensors)
            d_left = model(lb, rb).disparity
        r = pair_scores(model, p["left"], p["right"], p["bits"], d_left=d_left)
        if "gt" in p:
            m = compute_metrics(d_left[0, 0].numpy(), p["gt"], nodata=p["nodata"], valid=p["valid"])
            r.update(epe=m["epe"], d1=m["d1"], pixels=m.get("count", float("nan")))
        rows.append(r)
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["n_pairs"] = len(rows)
    out["band_refit"] = bands != model.card.in_chans or (model.card.provenance or {}).get("band_refit") is not None
    out["stretch"] = type(model.normalizer).__name__ == "BitDepthStretch"
    out["cpu_seconds"] = time.process_time() - t0
    # a model that learnt from the labelled tiles cannot be scored on them (its LOTO score is bench_accuracy's)
    out["saw_labelled_tiles"] = any("us3d-jax" in str(d) for d in (model.card.training.data or []))
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(out, indent=1))
    return out


def write_docs_block(name: str, text: str, heading: str) -> Path:
    """``text`` between ``<!-- NAME:start/end -->`` in docs/accuracy.md (appended under ``heading`` the first
    time); returns the file."""
    doc = ROOT / "docs" / "accuracy.md"
    body = doc.read_text()
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    block = f"{start}\n\n{text}\n{end}"
    if start in body and end in body:
        body = body[: body.index(start)] + block + body[body.index(end) + len(end):]
    else:
        body = body.rstrip() + f"\n\n{heading}\n\n" + block + "\n"
    doc.write_text(body)
    return doc


def table(results: dict, models: list[str], header: str) -> str:
    from rsadapt.recommend.scores import combine

    ranks = {}
    for dom in DOMAINS:
        scored = {m: results[m][dom] for m in models if dom in results[m]}
        comb = combine({m: {k: s[k] for k in ("ce", "census", "bounds")} for m, s in scored.items()
                        if all(math.isfinite(s[k]) for k in ("ce", "census", "bounds"))})
        order = sorted(comb, key=comb.get)
        ranks[dom] = {m: i + 1 for i, m in enumerate(order)}
    lines = [header, "",
             "| model | " + " | ".join(f"{d} CE px (rank)" for d in DOMAINS) + " | JAX labelled EPE px | D1 % |",
             "|---|" + "---:|" * (len(DOMAINS) + 2)]
    for m in models:
        cells = []
        for dom in DOMAINS:
            s = results[m].get(dom)
            if s is None:
                cells.append("-")
                continue
            flag = "" if s["bounds"] <= 0.05 else " ⚠bounds"
            cells.append(f"{s['ce']:.2f} ({ranks[dom].get(m, '-')}){flag}")
        lab = results[m].get("JAX labelled", {})
        seen = " †" if lab.get("saw_labelled_tiles") else ""
        epe = f"{lab['epe']:.2f}{seen}" if "epe" in lab else "-"
        d1 = f"{100 * lab['d1']:.1f}{seen}" if "d1" in lab else "-"
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {epe} | {d1} |")
    lines += ["", "† trained on these four labelled tiles (not a fair score; its leave-one-tile-out score is in "
              "the README's table)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(DEFAULT_MODELS), help="comma list of zoo tags, or 'all'")
    ap.add_argument("--extra", default="", help="NAME=local-dir:DIR,... (models outside the zoo)")
    ap.add_argument("--max-pairs", type=int, default=6)
    ap.add_argument("--crop", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--docs", action="store_true", help="write the table into docs/accuracy.md")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from rsadapt import zoo

    if not SHARED.is_dir():
        sys.exit(f"bench_domains: {SHARED} not found (the shared data)")
    tags = zoo.list_tags() if args.models == "all" else [t for t in args.models.split(",") if t]
    available = set(zoo.list_tags())
    specs = {t: t for t in tags if t in available}
    missing = [t for t in tags if t not in available]
    for item in filter(None, args.extra.split(",")):
        name, _, spec = item.partition("=")
        specs[name] = spec
    if missing:
        print(f"bench_domains: not in the zoo, skipped: {', '.join(missing)} (import them: rsadapt zoo list)",
              file=sys.stderr)
    key = hashlib.sha256(f"{args.max_pairs}:{args.crop}:v1".encode()).hexdigest()[:10]
    results = {m: {} for m in specs}
    for dom, spec in DOMAINS.items():
        pairs = read_pairs(spec, args.max_pairs, args.crop)
        for m, mspec in specs.items():
            t0 = time.time()
            results[m][dom] = score(m, mspec, dom, pairs, key)
            print(f"{dom:15s} {m:28s} CE {results[m][dom]['ce']:.3f} ({time.time() - t0:.0f} s)", file=sys.stderr,
                  flush=True)
    header = (f"`python benchmarks/bench_domains.py --max-pairs {args.max_pairs} --crop {args.crop}"
              f"{' --extra ...' if args.extra else ''} --docs`: "
              f"centre {args.crop}² crops of up to {args.max_pairs} pairs per domain; CE: left-right consistency (px, "
              f"image-mean; label-free); rank: recommend's combined score within the domain (1 = best); "
              f"⚠bounds: > 5 % of pixels at the model's range bounds; EPE / D1 (> 3 px) on the same crops of the "
              f"labelled tiles. GF-7 through 3-band models: input convs refitted to 1 band (+ stretch to 8 bits "
              f"for fixed-statistics cards).")
    text = table(results, list(specs), header)
    print(text)
    if args.docs:
        doc = write_docs_block("bench_domains", text, "## Domain shift, label-free (issue 22)")
        print(f"bench_domains: wrote {doc}", file=sys.stderr)


if __name__ == "__main__":
    main()
