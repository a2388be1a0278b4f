"""Train the seed networks on real unlabelled US3D pairs (issue 22): the manners of the study on real data.

    python benchmarks/run_real.py --name NAME --pairs us3d:../shared/data/us3d-unlabelled/jax?gt=0 \
        --manner unsupervised|teacher [--teacher dsmnet.us3d] [--student hmsmnet_lite.synth] \
        [--steps 1200] [--eval-every 100] [--patience 3] [--loss '{"gradient": 1.0}']

- ``unsupervised``: the student (synthetic-pretrained by default, as the study starts) is trained with
  the unsupervised multi-scale photometric loss on the real pairs themselves, early-stopped by their
  left-right consistency (CE), the study's criterion;
- ``teacher``: the teacher predicts every pair (right view re-aligned, left-right checked: a sparse
  pseudo label per pair, as ``rsadapt adapt --teacher`` does), and the student is trained supervised on
  ``realtex`` samples of those pairs (real crops with the sparse pseudo label, and crops warped by the
  hole-filled pseudo field, exact by construction), with the same CE stop on the real pairs.

None of the four labelled tiles (``../shared/data/us3d-jax``) is read, so bench_accuracy scores the
result on all four with their pairs and labels unseen. Everything runs on one thread
(``OMP_NUM_THREADS=1``); the final model goes to ``benchmarks/real/NAME/final`` with ``timing.json``
(core-seconds of the pseudo labels and of the training). A run that was stopped resumes where its last
checkpoint left it: run the same command again.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REAL_DIR = ROOT / "benchmarks" / "real"


def config_for(args, sources: Path | None) -> dict:
    crop = args.crop
    if args.manner == "teacher":
        train = (f"realtex:{sources.resolve()}:100000:{args.seed}?size={crop}&field=mix&real={args.real:g}"
                 f"&max_disp={args.max_disp:g}&vshift=1.5")
        val = f"us3d:{sources.resolve()}?gt=0&crop={args.val_crop}"
        manner, data = "supervised", {"crop": None}
    else:
        train, val = args.pairs, f"{args.pairs}{'&' if '?' in args.pairs else '?'}crop={args.val_crop}"
        manner, data = "unsupervised", {"crop": [crop, crop]}
    epochs = max(1, -(-args.steps // args.eval_every))
    return {
        "model": {"arch": args.student},
        "adapter": {"disp_range": list(args.disp_range), "normalization": "image"},
        "data": {"train": train, "val": val, "batch_size": 2, "flip": True, **data},
        "manner": manner,
        "optim": {"preset": "custom", "lr": args.lr, "schedule": "step", "step_size": max(1, epochs // 3),
                  "gamma": 0.5, "min_lr": 1e-5, "grad_clip": 5.0},
        "epochs": epochs, "steps_per_epoch": args.eval_every, "max_steps": args.steps, "seed": args.seed,
        "early_stop": {"criterion": "consistency", "patience": args.patience, "eval_at_start": True},
        "log": {"quiet": True},
        **({"loss": json.loads(args.loss)} if args.loss and args.manner == "unsupervised" else {}),
    }


def make_sources(args, folder: Path) -> float:
    """Teacher pseudo labels; returns their CPU seconds (0 when already made)."""
    if (folder / "done.json").is_file():
        return json.loads((folder / "done.json").read_text())["cpu_seconds"]
    import torch

    from rsadapt import zoo
    from rsadapt.adaptation import write_sources
    from rsadapt.api import load_dataset

    torch.set_num_threads(1)
    t0 = time.process_time()
    teacher = zoo.load_model(args.teacher, pretrained=True).eval()
    ids, shifts = write_sources(load_dataset(args.pairs, gt=False), teacher, folder, max_pairs=64, quiet=False)
    cpu = time.process_time() - t0
    (folder / "done.json").write_text(json.dumps({"teacher": args.teacher, "pairs": ids, "vertical_offsets": shifts,
                                                  "cpu_seconds": cpu}, indent=1))
    return cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", required=True)
    ap.add_argument("--pairs", required=True, help="dataset spec of the unlabelled real pairs")
    ap.add_argument("--manner", choices=("unsupervised", "teacher"), required=True)
    ap.add_argument("--teacher", default="dsmnet.us3d")
    ap.add_argument("--student", default="hmsmnet_lite.synth")
    ap.add_argument("--disp-range", type=float, nargs=2, default=(-48, 48))
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--patience", type=int, default=3)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--crop", type=int, default=224)
    ap.add_argument("--val-crop", type=int, default=512)
    ap.add_argument("--real", type=float, default=0.5)
    ap.add_argument("--max-disp", type=float, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--loss", default="", help='unsupervised loss options as JSON, e.g. \'{"gradient": 1.0}\' '
                    '(rsadapt.losses.unsupervised; the ablation of its robust terms)')
    args = ap.parse_args()
    os.environ.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    base = REAL_DIR / args.name
    base.mkdir(parents=True, exist_ok=True)
    src_cpu = make_sources(args, base / "sources") if args.manner == "teacher" else 0.0
    run = base / "run"
    recipe = base / "recipe.json"
    if (run / "checkpoints").is_dir() and any((run / "checkpoints").iterdir()):
        cmd = [sys.executable, "-m", "rsadapt", "train", "--resume", "--out", str(run), "--quiet"]
    else:
        if run.exists():
            shutil.rmtree(run)
        recipe.write_text(json.dumps(config_for(args, base / "sources"), indent=1))
        cmd = [sys.executable, "-m", "rsadapt", "train", "--config", str(recipe), "--out", str(run), "--quiet"]
    prior = json.loads((base / "train_cpu.json").read_text())["cpu_seconds"] if (base / "train_cpu.json").is_file() else 0.0
    t0 = time.time()
    code = subprocess.call(cmd, cwd=ROOT)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    train_cpu = prior + usage.ru_utime + usage.ru_stime
    (base / "train_cpu.json").write_text(json.dumps({"cpu_seconds": train_cpu}))
    if code != 0:
        sys.exit(f"run_real: training exited {code}; run the same command again to resume ({run})")
    final = base / "final"
    if final.exists():
        shutil.rmtree(final)
    shutil.copytree(run / "final", final)
    (final / "timing.json").write_text(json.dumps({
        "cpu_seconds": src_cpu + train_cpu, "pseudo_label_cpu_seconds": src_cpu, "train_cpu_seconds": train_cpu,
        "wall_seconds": time.time() - t0, "threads": 1, "manner": args.manner, "pairs": args.pairs,
        "teacher": args.teacher if args.manner == "teacher" else None, "student": args.student}, indent=1))
    print(f"run_real: {final} ({src_cpu + train_cpu:.0f} CPU s)")


if __name__ == "__main__":
    main()
