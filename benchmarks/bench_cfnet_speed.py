"""CFNet inference speed before/after the CPU speed-ups, at equal output.

The "before" network is the plugin as it was at a git revision (default: the commit that made it
reproduce the authors' outputs, before any speed work), imported from ``git show`` into a temporary
package; the "after" one is the working tree's. Both get the same weights — the README recipe of
``../shared/reference`` when present (then on its real US3D input), else seed-0 random weights — and
run interleaved, so machine load affects both alike. Prints, per size, the fastest of ``--runs``
passes as CPU seconds (summed over threads; robust on a shared machine) and wall seconds, the
speed-up, and how far the two outputs are apart.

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
BASELINE_REV = "9a75b2d"
FILES = ("__init__.py", "blocks.py", "cost.py", "model.py")


def import_baseline(rev: str, where: Path):
    """The plugin package at ``rev`` as module ``rsadapt_cfnet_baseline``."""
    pkg = where / "rsadapt_cfnet_baseline"
    pkg.mkdir()
    for name in FILES:
        text = subprocess.run(["git", "show", f"{rev}:plugins/rsadapt_cfnet/{name}"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
        (pkg / name).write_text(text)
    sys.path.insert(0, str(where))
    return importlib.import_module("rsadapt_cfnet_baseline.model")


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
    parser.add_argument("--baseline", default=BASELINE_REV, help="git revision of the 'before' plugin")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from rsadapt_cfnet import model as current

    with tempfile.TemporaryDirectory() as tmp:
        baseline = import_baseline(args.baseline, Path(tmp))
        before = baseline.cfnet(disp_range=tuple(args.disp_range)).eval()
        after = current.cfnet(disp_range=tuple(args.disp_range)).eval()
        print(f"cfnet disp_range={tuple(args.disp_range)}, {args.threads} thread(s), best of {args.runs}; "
              f"before = plugin at {args.baseline}")
        print(f"{'size':>5} {'before cpu s':>12} {'after cpu s':>11} {'speed-up':>8} {'before wall':>11} "
              f"{'after wall':>10} {'mean |Δ| px':>11} {'max |Δ| px':>10}")
        for size in args.sizes:
            state, left, right = weights_and_input(after, size)
            before.load_state_dict(state)
            after.load_state_dict(state)
            best = {"before": (float("inf"), float("inf")), "after": (float("inf"), float("inf"))}
            outs = {}
            with torch.inference_mode():
                before(left, right)
                after(left, right)
                for _ in range(args.runs):
                    for name, model in (("before", before), ("after", after)):
                        cpu, wall, outs[name] = timed(model, left, right)
                        best[name] = (min(best[name][0], cpu), min(best[name][1], wall))
            diff = (outs["before"] - outs["after"]).abs()
            print(f"{size:>5} {best['before'][0]:>12.3f} {best['after'][0]:>11.3f} "
                  f"{best['before'][0] / best['after'][0]:>7.2f}× {best['before'][1]:>11.3f} {best['after'][1]:>10.3f} "
                  f"{float(diff.mean()):>11.2e} {float(diff.max()):>10.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
