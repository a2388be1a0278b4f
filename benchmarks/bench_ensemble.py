"""Does averaging the published models help the label-free pipeline? (issue 21's accuracy goal)

On the four shared US3D tiles (their LiDAR read only to score), with the right view re-aligned
(``valign``): ``dsmnet.us3d`` adapted to each tile alone (``benchmarks/loto/dsmnet.us3d/<tile>/adapted``,
made by ``run_loto.py --adapt-from dsmnet.us3d``), ``dsmnet.us3d`` and ``stereonet.us3d`` zero-shot, and
the per-pixel mean and median of those predictions. The imported models must be in the user zoo
(``rsadapt zoo import``; set ``RSADAPT_ZOO_PATH`` to it). One thread.

    RSADAPT_ZOO_PATH=~/.rsadapt/zoo python benchmarks/bench_ensemble.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_accuracy as B  # noqa: E402

from rsadapt import zoo  # noqa: E402
from rsadapt.model_name import local_dir  # noqa: E402
from rsadapt.tta import predict_with_tta  # noqa: E402


def main() -> int:
    tiles = B.shared_tiles_or_none("bench_ensemble")
    if tiles is None:
        return 2
    adapted_dirs = {s["meta"]["id"]: B.LOTO_DIR / "dsmnet.us3d" / s["meta"]["id"] / "adapted" for s in tiles}
    missing = [str(p) for p in adapted_dirs.values() if not (p / "card.json").is_file()]
    if missing:
        print(f"bench_ensemble: no adapted fold model at {missing[0]} (run run_loto.py --adapt-from dsmnet.us3d)",
              file=sys.stderr)
        return 2
    models = {"dsmnet.us3d adapted on the tile": {t: zoo.load_model(local_dir(p)).eval() for t, p in adapted_dirs.items()}}
    for tag in ("dsmnet.us3d", "stereonet.us3d"):
        model = zoo.load_model(tag).eval()
        models[f"{tag} zero-shot"] = {t: model for t in adapted_dirs}
    preds = {}
    print("method (+valign)                                   EPE px   D1 %")
    for name, per_tile in models.items():
        out = {}
        for s in tiles:
            with torch.inference_mode():
                d = predict_with_tta(per_tile[s["meta"]["id"]], s["left"][None].float(), s["right"][None].float(),
                                     ("valign",))
            out[s["meta"]["id"]] = d[0, 0].numpy()
        preds[name] = out
        r = B.score(out, tiles)["image_mean"]
        print(f"{name:50s} {r['epe']:6.3f} {100 * r['d1_abs3']:6.2f}", flush=True)
    names = list(preds)
    for combo in ((names[0], names[2]), (names[1], names[2]), tuple(names)):
        for how, fn in (("mean", np.mean), ("median", np.median))[: 2 if len(combo) > 2 else 1]:
            out = {t: fn([preds[n][t] for n in combo], axis=0) for t in adapted_dirs}
            r = B.score(out, tiles)["image_mean"]
            label = f"{how} of {' + '.join(n.split(' ')[0] + ('*' if 'adapted' in n else '') for n in combo)}"
            print(f"{label:50s} {r['epe']:6.3f} {100 * r['d1_abs3']:6.2f}")
    print("(* adapted on the tile; image-mean over the tiles)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
