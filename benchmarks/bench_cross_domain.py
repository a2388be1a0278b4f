"""`rsadapt adapt` to another city (Omaha) and another sensor (GaoFen-7), label-free (issue 22).

    RSADAPT_ZOO_PATH=<zoo with the imported models> python benchmarks/bench_cross_domain.py \
        [--runs dsmnet.us3d@OMA,hmsmnet_lite.us3d@GF-7,...] [--teacher TAG] [--max-pairs 3] [--steps 150] \
        [--docs]

Each run is ``rsadapt adapt --dataset <domain> --model <model>`` on one thread (``OMP_NUM_THREADS=1``)
into ``benchmarks/results/cross/<model>@<domain>/`` (kept: a finished run is not redone; a killed one is
resumed with ``--resume``). The table: CE (left-right consistency of the real target pairs, px) before →
after with the step kept, the CE curve, and the run's core-seconds. No label exists for these pairs, so
this is all that can be said on them; whether a lower CE means a lower error is measured on the
labelled tiles by bench_accuracy (``run_loto.py --stage adapt``).
``--docs`` writes the table into docs/accuracy.md between ``<!-- bench_cross_domain:start/end -->``.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
OUT = ROOT / "benchmarks" / "results" / "cross"
DOMAINS = {
    "JAX unlabelled": f"us3d:{SHARED / 'us3d-unlabelled' / 'jax'}?gt=0",
    "OMA": f"us3d:{SHARED / 'us3d-unlabelled' / 'oma'}?gt=0",
    "GF-7": f"folder:{SHARED / 'whu-gf7-unlabelled'}",
}
DEFAULT_RUNS = "dsmnet.us3d@OMA,hmsmnet_lite.us3d@OMA,dsmnet.us3d@GF-7,hmsmnet_lite.us3d@GF-7"


def run_one(model: str, domain: str, args) -> dict:
    name = f"{model}@{domain.replace(' ', '_')}" + (f"+teacher-{args.teacher}" if args.teacher else "")
    out = OUT / name
    report = out / "report.json"
    if report.is_file():
        return {**json.loads(report.read_text()), "name": name}
    cmd = [sys.executable, "-m", "rsadapt", "adapt", "--dataset", DOMAINS[domain], "--model", model, "--out",
           str(out), "--max-pairs", str(args.max_pairs), "--steps", str(args.steps), "--eval-every",
           str(args.eval_every), "--val-crop", str(args.val_crop), "--quiet"]
    if args.teacher:
        cmd += ["--teacher", args.teacher]
    if (out / "adapt.json").is_file():
        cmd.append("--resume")
    out.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    code = subprocess.call(cmd, cwd=ROOT, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if code != 0:
        print(f"bench_cross_domain: {name} failed ({code}); rerun to resume", file=sys.stderr)
        return {"name": name, "failed": code}
    data = json.loads(report.read_text())
    data["cpu_seconds"] = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    report.write_text(json.dumps(data, indent=1))
    return {**data, "name": name}


def table(rows: list[dict], args) -> str:
    lines = [f"`python benchmarks/bench_cross_domain.py --runs {args.runs} --max-pairs {args.max_pairs} --steps "
             f"{args.steps}{' --teacher ' + args.teacher if args.teacher else ''} --docs`: `rsadapt adapt` "
             f"(label-free) on the first {args.max_pairs} pairs of each domain; CE of the real target pairs "
             f"(centre {args.val_crop}², px) before → after (the step kept); one thread.", "",
             "| start model | domain | teacher | CE before | CE after | kept step / run | CE curve | core-s |",
             "|---|---|---|---:|---:|---:|---|---:|"]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['name']} | failed ({r['failed']}) | | | | | | |")
            continue
        model, _, domain = r["name"].partition("@")
        domain = domain.split("+teacher")[0].replace("_", " ")
        curve = " ".join(f"{c:.2f}" for _, c in r["ce_curve"])
        cpu = f"{r['cpu_seconds']:.0f}" if r.get("cpu_seconds") else "-"
        lines.append(f"| {model} | {domain} | {r.get('teacher') or '-'} | {r['ce_before']:.3f} | {r['ce_after']:.3f} | "
                     f"{r['best_step']} / {r['steps']} | {curve} | {cpu} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=DEFAULT_RUNS, help="MODEL@DOMAIN,... (domains: " + ", ".join(DOMAINS) + ")")
    ap.add_argument("--teacher")
    ap.add_argument("--max-pairs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--val-crop", type=int, default=512)
    ap.add_argument("--docs", action="store_true")
    args = ap.parse_args()
    rows = []
    for item in args.runs.split(","):
        model, _, domain = item.partition("@")
        if domain not in DOMAINS:
            sys.exit(f"bench_cross_domain: unknown domain {domain!r} in --runs (known: {', '.join(DOMAINS)})")
        rows.append(run_one(model, domain, args))
        print(f"{item}: {rows[-1].get('ce_before', float('nan')):.3f} -> {rows[-1].get('ce_after', float('nan')):.3f}",
              file=sys.stderr, flush=True)
    text = table(rows, args)
    print(text)
    if args.docs:
        from bench_domains import write_docs_block  # the same marked block in docs/accuracy.md

        write_docs_block("bench_cross_domain", text, "### Adapting to another city and another sensor")

if __name__ == "__main__":
    main()
