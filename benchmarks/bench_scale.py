"""Scaling of ``predict`` over processes (torchrun): Mpx/s at 1 and 2 processes for a batch of scenes and for
one large scene, beside the ideal line, and the peak resident memory of each process.

    python benchmarks/bench_scale.py [--procs 1,2] [--scene 8192] [--batch 4x2048] [--tile 1024]
                                     [--overlap 128] [--model hmsmnet_tiny | ZOO_TAG | MODEL_DIR]
                                     [--cores N | --threads T] [--device cpu]

Every configuration gets the same cores: each of N processes runs ``cores // N`` torch threads
(``OMP_NUM_THREADS``), so the ideal line is N × (one process's Mpx/s) only when one process cannot use all
of them. The model defaults to an untrained ``hmsmnet_tiny`` (saved once, so every rank loads the same
weights); the figures are about throughput, not accuracy. Scenes are textured synthetic pairs written as
tiled, deflate-compressed TIFFs (benchmarks/bench_predict.py). "run s" is the ledger's own clock (from the
plan to the last output); "wall s" adds process start, imports and the process group.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_predict import write_scene  # noqa: E402


def _model_dir(spec: str, folder: Path) -> str:
    import torch

    import rsadapt
    from rsadapt.resolver import parse

    if parse(spec).kind != "arch":
        return spec  # a zoo tag or a model folder: the same weights everywhere already

    torch.manual_seed(0)
    model = rsadapt.adapt(spec, disp_range=(-16, 16), normalization="image").eval()
    rsadapt.save_pretrained(model, folder / "model")
    return str(folder / "model")


def _run(procs: int, cores: int, argv: list[str], out_dir: Path, threads: int | None = None) -> dict:
    threads = threads or max(1, cores // procs)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    env.pop("WORLD_SIZE", None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}",
           "-m", "rsadapt", "predict", *argv, "--out-dir", str(out_dir), "--quiet"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    from rsadapt.predict.ledger import Ledger

    rows = Ledger(out_dir).entries()
    (summary,) = [r for r in rows if r.get("kind") == "run"]
    peaks: dict[int, float] = {}
    for r in rows:
        if r.get("peak_rss_mb") is not None:
            peaks[r["rank"]] = max(peaks.get(r["rank"], 0.0), float(r["peak_rss_mb"]))
    return {"procs": procs, "threads": threads, "mpx": summary["mpx"], "run_s": summary["seconds"],
            "wall_s": wall, "mpx_per_s": summary["mpx_per_s"], "peak_rss_mb": [peaks[k] for k in sorted(peaks)]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--procs", default="1,2", help="process counts, e.g. 1,2")
    p.add_argument("--scene", type=int, default=8192, help="side of the one large scene (0: skip)")
    p.add_argument("--batch", default="4x2048", help="COUNTxSIDE scenes of the batch (empty: skip)")
    p.add_argument("--tile", type=int, default=1024)
    p.add_argument("--overlap", type=int, default=128)
    p.add_argument("--model", default="hmsmnet_tiny")
    p.add_argument("--cores", type=int, default=os.cpu_count() or 1, help="cores shared by the processes")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per process, whatever the count (default: cores // N)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="also print every measurement as a JSON line")
    args = p.parse_args()
    procs = [int(n) for n in args.procs.split(",")]
    with tempfile.TemporaryDirectory(prefix="rsadapt-scale-") as tmp:
        folder = Path(tmp)
        model = _model_dir(args.model, folder)
        common = ["--model", model, "--tile", str(args.tile), "--overlap", str(args.overlap), "--device", args.device]
        workloads = []
        if args.batch:
            count, side = (int(v) for v in args.batch.lower().split("x"))
            lines = []
            for i in range(count):
                sub = folder / f"b{i}"
                sub.mkdir()
                left, right = write_scene(sub, side, seed=i)
                left = left.rename(sub / f"s{i}_left.tif")  # distinct stems: distinct outputs
                lines.append(f"{left} {right}")
            (folder / "batch.txt").write_text("\n".join(lines) + "\n")
            workloads.append((f"batch {count}x{side}²", ["--batch", str(folder / "batch.txt")]))
        if args.scene:
            left, right = write_scene(folder, args.scene)
            workloads.append((f"scene {args.scene}²", ["--left", str(left), "--right", str(right)]))
        print(f"predict scaling, {args.model}, tile {args.tile} overlap {args.overlap}, {args.cores} core(s) shared, "
              f"{args.device}")
        print(f"{'workload':<18}{'procs':>6}{'threads':>8}{'Mpx':>8}{'run s':>8}{'wall s':>8}{'Mpx/s':>8}"
              f"{'ideal':>8}{'eff.':>7}  peak RSS per process (MB)")
        for name, argv in workloads:
            base = None
            for n in procs:
                r = _run(n, args.cores, [*common, *argv], folder / f"out-{name.split()[0]}-{n}", args.threads)
                base = base if base is not None else r["mpx_per_s"] / n  # per process, from the first count
                ideal = base * n
                print(f"{name:<18}{n:>6}{r['threads']:>8}{r['mpx']:>8.1f}{r['run_s']:>8.1f}{r['wall_s']:>8.1f}"
                      f"{r['mpx_per_s']:>8.3f}{ideal:>8.3f}{r['mpx_per_s'] / ideal:>7.0%}  "
                      f"{', '.join(f'{m:.0f}' for m in r['peak_rss_mb'])}", flush=True)
                if args.json:
                    print(json.dumps({"workload": name, **r, "ideal": ideal}))


if __name__ == "__main__":
    main()
