"""CFNet inference speed before/after the CPU speed-ups, at equal output.

The "before" networks are the plugin as it was at git revisions (default: 9a75b2d, the commit that
made it reproduce the authors' outputs, before any speed work, and 77b7470, the first speed-up),
each imported from ``git show`` into a temporary package; "now" is the working tree's. All get the
same weights — the README recipe of ``../shared/reference`` when present (then on its real US3D
input), else seed-0 random weights — and run interleaved, so machine load affects them alike.
Prints, per size and network, the fastest of ``--runs`` passes as CPU seconds (summed over threads;
robust on a shared machine) and wall seconds, the working tree's speed-up over it (CPU and wall),
and how far its output is from the working tree's.

    python benchmarks/bench_cfnet_speed.py --threads 2 --sizes 256 512
"""
from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT.parent / "shared" / "reference"
BASELINE_REVS = ("9a75b2d", "77b7470")
FILES = ("__init__.py", "blocks.py", "cost.py", "model.py")


def import_baseline(rev: str, where: Path):
    """The plugin package at ``rev`` as module ``rsadapt_cfnet_at_<rev>``."""
    name = "rsadapt_cfnet_at_" + "".join(ch if ch.isalnum() else "_" for ch in rev)
    pkg = where / name
    pkg.mkdir()
    for filename in FILES:
        text = subprocess.run(["git", "show", f"{rev}:plugins/rsadapt_cfnet/{filename}"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
        (pkg / filename).write_text(text)
    if str(where) not in sys.path:
        sys.path.insert(0, str(where))
    return importlib.import_module(f"{name}.model")


def weights_and_input(model, size: int):
    state = model.state_dict()
    shapes = REFERENCE / "cfnet_state_dict_shapes.json"
    golden = REFERENCE / "golden_cfnet.safetensors"
    if shapes.exists():
        sys.path.insert(0, str(ROOT / "tests"))
        from reference_weights import recipe_state_dict

        state = recipe_state_dict(shapes)
    else:
        torch.manual_seed(0)
    if golden.exists():
        from safetensors.torch import load_file

        data = load_file(str(golden))
        left, right = (F.interpolate(data[k], size=(size, size), mode="bilinear", align_corners=False)
                       for k in ("left", "right"))
    else:
        left = torch.randn(1, 3, size, size)
        right = torch.roll(left, -4, 3)
    return state, left, right


def timed(model, left, right):
    start, cpu = time.perf_counter(), time.process_time()
    out = model(left, right).disparity
    return time.process_time() - cpu, time.perf_counter() - start, out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--disp-range", type=int, nargs=2, default=[0, 192])
    parser.add_argument("--baseline", nargs="+", default=list(BASELINE_REVS),
                        help="git revision(s) of the 'before' plugin")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    import rsadapt

    disp_range = tuple(args.disp_range)
    with tempfile.TemporaryDirectory() as tmp:
        models = {rev: import_baseline(rev, Path(tmp)).cfnet(disp_range=disp_range).eval() for rev in args.baseline}
        models["now"] = rsadapt.create_model("cfnet", disp_range=disp_range).eval()
        print(f"cfnet disp_range={disp_range}, {args.threads} thread(s), torch {torch.__version__}, best of "
              f"{args.runs} interleaved runs; 'now' = working tree, others = plugin at that revision")
        print(f"{'size':>5} {'plugin':>8} {'cpu s':>7} {'wall s':>7} {'now ×cpu':>8} {'now ×wall':>9} "
              f"{'mean |Δ| px':>11} {'max |Δ| px':>10}")
        for size in args.sizes:
            state, left, right = weights_and_input(models["now"], size)
            for model in models.values():
                model.load_state_dict(state)
            best = {name: (float("inf"), float("inf")) for name in models}
            outs = {}
            with torch.inference_mode():
                for model in models.values():
                    model(left, right)
                for _ in range(args.runs):
                    for name, model in models.items():
                        cpu, wall, outs[name] = timed(model, left, right)
                        best[name] = (min(best[name][0], cpu), min(best[name][1], wall))
            now_cpu, now_wall = best["now"]
            for name in models:
                diff = (outs[name] - outs["now"]).abs()
                print(f"{size:>5} {name:>8} {best[name][0]:>7.3f} {best[name][1]:>7.3f} "
                      f"{best[name][0] / now_cpu:>7.2f}× {best[name][1] / now_wall:>8.2f}× "
                      f"{float(diff.mean()):>11.2e} {float(diff.max()):>10.3g}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
