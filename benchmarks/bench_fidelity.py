"""How far each plugin is from the authors' own output (``../shared/reference``).

With the regenerated weights of ``../shared/reference/README.md`` (tests/reference_weights.py) and the
golden input, prints per plugin the mean, 99th percentile and maximum |Δ| in px against the golden
disparity at 1 and 2 threads (the goldens were made with one thread), and the same after a round trip
through ``rsadapt convert`` of an authors'-format checkpoint (``{'model': …}`` with ``module.``
prefixes for CFNet, ``{'state_dict': …}`` for PASMnet). Exits 2 with a one-line reason when
../shared/reference is absent.

    python benchmarks/bench_fidelity.py
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT.parent / "shared" / "reference"
SETTINGS = {"cfnet": {"disp_range": (0, 192)}, "pasmnet": {"disp_range": (0, 256), "valid_closing": False}}
WRAP = {"cfnet": lambda sd: {"model": {f"module.{k}": v for k, v in sd.items()}},
        "pasmnet": lambda sd: {"state_dict": sd}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--archs", nargs="+", default=sorted(SETTINGS), choices=sorted(SETTINGS))
    args = parser.parse_args(argv)
    if not REFERENCE.is_dir():
        print(f"bench_fidelity: {REFERENCE} not found (the shared reference data)", file=sys.stderr)
        return 2
    sys.path.insert(0, str(ROOT / "tests"))
    from reference_weights import disparity_error, recipe_state_dict
    from safetensors.torch import load_file

    import rsadapt
    from rsadapt.convert import convert_checkpoint
    from rsadapt.model_name import local_dir

    print("arch     source                     threads   mean |Δ| px    p99 |Δ| px    max |Δ| px")
    for arch in args.archs:
        data = load_file(str(REFERENCE / f"golden_{arch}.safetensors"))
        state = recipe_state_dict(REFERENCE / f"{arch}_state_dict_shapes.json")
        model = rsadapt.create_model(arch, **SETTINGS[arch])
        model.load_state_dict(state, strict=True)
        models = {"recipe state_dict": model.eval()}
        with tempfile.TemporaryDirectory() as tmp:
            ckpt = Path(tmp) / f"{arch}_authors.pth"
            torch.save(WRAP[arch](state), ckpt)
            settings = dict(SETTINGS[arch])
            out = convert_checkpoint(arch, ckpt, Path(tmp) / "converted", disp_range=settings.pop("disp_range"),
                                     normalization="none", **settings)
            models["rsadapt convert"] = rsadapt.create_model(local_dir(out), pretrained=True).eval()
        for source, net in models.items():
            for threads in (1, 2):
                torch.set_num_threads(threads)
                with torch.inference_mode():
                    pred = net(data["left"], data["right"]).disparity
                mean, p99, worst = disparity_error(pred, data["disparity"])
                print(f"{arch:8s} {source:26s} {threads:7d} {mean:12.2e} {p99:13.2e} {worst:13.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
