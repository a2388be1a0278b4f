"""Does ``rsadapt recommend`` choose well without ground truth? Both validations of issue 15.

    OMP_NUM_THREADS=1 nice -n 5 python benchmarks/bench_recommend.py [--quick] [--work runs/bench_recommend]

1. Synthetic study matrix, region × sensor presets: one small model (hmsmnet_tiny) trained per candidate
   training set; held-out targets (every region × sensor, other seeds). Per target, the candidates'
   domain distances (the recommended order) against the true EPE of the candidates' models on it:
   Spearman, and the top recommendation's EPE against the best candidate's. Twice: with the in-domain
   candidate (same region and sensor) among them, and without it (the user's domain is not on offer).
   The study's claim: does region similarity predict EPE better than sensor similarity?
2. Real: the shared US3D tiles; the zoo models ranked by CE (and by the combined label-free score)
   against their EPE on the same centre crops: Spearman and pairwise agreement.

Trained runs are reused from ``--work`` (delete it to retrain). Prints every number and writes
``benchmarks/results/bench_recommend.json``. The default 3 regions × 3 sensors at 300 steps cost about
12 CPU-minutes on one thread (the nine trainings ~65 s each; they can run as parallel workers,
``--train-shard I/K``, before the benchmark itself reuses them).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from rsadapt.recommend import (domain_distance, model_scores, pairwise_agreement, profile_dataset,  # noqa: E402
                               spearman)
from rsadapt.recommend.encoder import build_encoder  # noqa: E402
from rsadapt.recommend.profile import GROUPS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
US3D = ROOT.parent / "shared" / "data" / "us3d-jax"
# 3-band views of every sensor: GaoFen-7 is panchromatic (its band thrice), GeoEye-1's red, green, blue
SENSOR_BANDS = {"wv3": "", "gf7": "&bands=0,0,0", "geoeye": "&bands=4,2,1", "superview": ""}
DISP_RANGE = [-48, 48]


def synth_spec(region: str, sensor: str, n: int, seed: int, size: int, cache: bool = False) -> str:
    return f"synth:{region}+{sensor}:{n}:{seed}?size={size}{SENSOR_BANDS[sensor]}" + ("&cache=1" if cache else "")


def train_candidate(spec: str, val_spec: str, run_dir: Path, steps: int, crop: int) -> Path:
    from rsadapt.train import run_training

    final = run_dir / "final"
    if (final / "card.json").is_file():
        return final
    config = {"model": {"arch": "hmsmnet_tiny"},
              "adapter": {"disp_range": DISP_RANGE, "normalization": "image"},
              "data": {"train": spec, "val": val_spec, "crop": [crop, crop], "batch_size": 4, "flip": True,
                       "val_max_samples": 2},
              "manner": "supervised", "optim": {"preset": "custom", "lr": 1e-3, "schedule": "constant"},
              "epochs": 1, "steps_per_epoch": steps, "max_steps": steps, "seed": 0, "device": "cpu",
              "early_stop": {"criterion": "none"}, "log": {"quiet": True, "curves": False}}
    resume = (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir())
    if run_dir.is_dir() and not resume:  # interrupted before its first checkpoint: start it again
        import shutil

        shutil.rmtree(run_dir)
    result = run_training(config, run_dir, quiet=True, resume=resume)
    return Path(result.final_dir) if result.final_dir else final


def _epe(model, spec: str, max_samples=None) -> float:
    from rsadapt.evaluate import evaluate

    res = evaluate(model, [spec], max_samples=max_samples, progress=False)
    return float(res["datasets"][spec]["image_mean"]["epe"])


def weights_cv(cands, dist, epe) -> dict:
    """Group weights chosen on the other targets, tested on each held-out one (leave one target out): what
    a calibration of the distance on a study matrix would buy. Weights from {0, 1, 2} per group."""
    import itertools

    groups = [g for g in GROUPS if g in dist[(cands[0], cands[0])]]
    grid = [w for w in itertools.product((0, 1, 2), repeat=len(groups)) if any(w)]

    def total(t, c, w):
        return sum(wi * dist[(t, c)][g] for wi, g in zip(w, groups)) / sum(w)

    def rho(t, w, include_self):
        pool = [c for c in cands if include_self or c != t]
        return spearman([total(t, c, w) for c in pool], [epe[(t, c)] for c in pool])

    out = {}
    for include_self, label in ((True, "with_self"), (False, "without_self")):
        held, gaps, chosen = [], [], []
        for t in cands:
            train = [u for u in cands if u != t]
            best = max(grid, key=lambda w: np.nanmean([rho(u, w, include_self) for u in train]))
            chosen.append(dict(zip(groups, best)))
            held.append(rho(t, best, include_self))
            pool = [c for c in cands if include_self or c != t]
            top = min(pool, key=lambda c: total(t, c, best))
            gaps.append(epe[(t, top)] / min(epe[(t, c)] for c in pool) - 1.0)
        out[label] = {"spearman_per_target": held, "spearman_mean": float(np.nanmean(held)),
                      "top1_gap_per_target": gaps, "top1_within_10pct": int(sum(g <= 0.10 + 1e-12 for g in gaps)),
                      "weights_per_fold": chosen}
        print(f"  group weights calibrated on the other targets (leave one target out), {label.replace('_', ' ')}: "
              f"held-out Spearman mean {np.nanmean(held):.3f} (per target {', '.join(f'{r:.2f}' for r in held)}); "
              f"top-1 within 10 % on {out[label]['top1_within_10pct']}/{len(gaps)}; weights of fold 1: {chosen[0]}")
    return out


def synthetic(args, enc) -> dict:
    from rsadapt import zoo
    from rsadapt.model_name import local_dir

    regions, sensors = args.regions.split(","), args.sensors.split(",")
    work = Path(args.work)
    cands = [(r, s) for r in regions for s in sensors]
    cand_spec = {c: synth_spec(*c, args.train_pairs, 1000, args.size, cache=True) for c in cands}
    target_spec = {c: synth_spec(*c, args.target_pairs, 777000, args.size) for c in cands}
    t0, c0 = time.time(), time.process_time()
    models = {}
    if args.train_shard:  # "I/K": train only every K-th candidate from the I-th (parallel workers), then stop
        i0, k = (int(v) for v in args.train_shard.split("/"))
        for c in cands[i0::k]:
            train_candidate(cand_spec[c], synth_spec(*c, 2, 999999, args.size),
                            work / f"{c[0]}+{c[1]}_{args.steps}steps_{args.train_pairs}pairs_{args.size}px", args.steps,
                            args.crop)
            print(f"  trained {c[0]}+{c[1]} (shard {args.train_shard}, {time.process_time() - c0:.0f} s CPU)", flush=True)
        return {}
    for i, c in enumerate(cands):
        final = train_candidate(cand_spec[c], synth_spec(*c, 2, 999999, args.size), work / f"{c[0]}+{c[1]}_{args.steps}steps_{args.train_pairs}pairs_{args.size}px", args.steps, args.crop)
        models[c] = zoo.load_model(local_dir(final), pretrained=True).eval()
        print(f"  trained {i + 1}/{len(cands)} {c[0]}+{c[1]} ({time.time() - t0:.0f} s wall, "
              f"{time.process_time() - c0:.0f} s CPU so far)", flush=True)
    profiles = {}
    for c in cands:
        profiles[("cand", c)] = profile_dataset(cand_spec[c].replace("&cache=1", ""), max_pairs=args.profile_pairs,
                                                encoder=enc)
        profiles[("target", c)] = profile_dataset(target_spec[c], max_pairs=args.target_pairs, encoder=enc)
    print(f"  profiles done ({time.process_time() - c0:.0f} s CPU)", flush=True)
    epe, dist, ce = {}, {}, {}
    for t in cands:
        tds = None
        for c in cands:
            epe[(t, c)] = _epe(models[c], target_spec[t])
            dist[(t, c)] = domain_distance(profiles[("target", t)], profiles[("cand", c)])
            if tds is None:
                from rsadapt.api import load_dataset

                tds = load_dataset(target_spec[t], gt=False)
            ce[(t, c)] = model_scores(models[c], tds, max_pairs=args.target_pairs, crop=None)["ce"]
    print(f"  evaluations done ({time.process_time() - c0:.0f} s CPU)\n", flush=True)

    def per_target(include_self: bool, key=lambda t, c: dist[(t, c)]["total"]):
        rhos, gaps = [], []
        for t in cands:
            pool = [c for c in cands if include_self or c != t]
            pred = [key(t, c) for c in pool]
            true = [epe[(t, c)] for c in pool]
            rhos.append(spearman(pred, true))
            top = pool[int(np.argmin(pred))]
            gaps.append(epe[(t, top)] / min(true) - 1.0)
        return rhos, gaps

    out = {"candidates": [f"{r}+{s}" for r, s in cands], "epe": {}, "distance": {}, "ce": {}}
    print("true EPE (px, image mean) of each candidate's model (columns) on each held-out target (rows):")
    print(f"{'target':<20}" + "".join(f"{r[:6] + '+' + s:>14}" for r, s in cands))
    for t in cands:
        print(f"{t[0] + '+' + t[1]:<20}" + "".join(f"{epe[(t, c)]:>14.3f}" for c in cands))
        out["epe"][f"{t[0]}+{t[1]}"] = {f"{c[0]}+{c[1]}": epe[(t, c)] for c in cands}
        out["distance"][f"{t[0]}+{t[1]}"] = {f"{c[0]}+{c[1]}": dist[(t, c)] for c in cands}
        out["ce"][f"{t[0]}+{t[1]}"] = {f"{c[0]}+{c[1]}": ce[(t, c)] for c in cands}
    print("\ndomain distance (the recommended order; lower = recommended first):")
    for t in cands:
        print(f"{t[0] + '+' + t[1]:<20}" + "".join(f"{dist[(t, c)]['total']:>14.3f}" for c in cands))
    summary = {}
    print()
    for include_self, label in ((True, "with the in-domain candidate"), (False, "without it (held-out domain)")):
        rhos, gaps = per_target(include_self)
        within = sum(g <= 0.10 + 1e-12 for g in gaps)
        summary["with_self" if include_self else "without_self"] = {
            "spearman_per_target": rhos, "spearman_mean": float(np.nanmean(rhos)), "spearman_min": float(np.nanmin(rhos)),
            "top1_gap_per_target": gaps, "top1_gap_mean": float(np.mean(gaps)), "top1_within_10pct": within}
        print(f"recommended order vs true EPE, {label}: Spearman mean {np.nanmean(rhos):.3f} "
              f"(min {np.nanmin(rhos):.3f}, per target {', '.join(f'{r:.2f}' for r in rhos)}); "
              f"top recommendation's EPE within 10 % of the best on {within}/{len(gaps)} targets "
              f"(mean excess {100 * np.mean(gaps):.1f} %)")
        for g in GROUPS:
            if g in dist[(cands[0], cands[0])]:
                r_g, _ = per_target(include_self, key=lambda t, c, g=g: dist[(t, c)][g])
                summary.setdefault("groups", {}).setdefault(label, {})[g] = float(np.nanmean(r_g))
        r_ce, g_ce = per_target(include_self, key=lambda t, c: ce[(t, c)])
        summary.setdefault("ce_selection", {})[label] = {"spearman_mean": float(np.nanmean(r_ce)),
                                                         "top1_gap_mean": float(np.mean(g_ce))}
        print("  per descriptor group (Spearman mean): "
              + ", ".join(f"{g} {v:.2f}" for g, v in summary["groups"][label].items()))
        print(f"  CE of each candidate's model on the target instead (label-free model selection): Spearman mean "
              f"{np.nanmean(r_ce):.3f}, top-1 mean excess {100 * np.mean(g_ce):.1f} %")
    summary["weights_cv"] = weights_cv(cands, dist, epe)
    # the study's claim: region similarity vs sensor similarity as predictors of EPE
    rho_region, rho_sensor, ratio_r, ratio_s = [], [], [], []
    for t in cands:
        pool = [c for c in cands if c != t]
        true = [epe[(t, c)] for c in pool]
        rho_region.append(spearman([float(c[0] != t[0]) for c in pool], true))
        rho_sensor.append(spearman([float(c[1] != t[1]) for c in pool], true))
        same_region = [epe[(t, c)] for c in pool if c[0] == t[0]]
        same_sensor = [epe[(t, c)] for c in pool if c[1] == t[1]]
        ratio_r.append(float(np.mean(same_region)) / min(true))
        ratio_s.append(float(np.mean(same_sensor)) / min(true))
    claim = {"spearman_region_mismatch": float(np.nanmean(rho_region)),
             "spearman_sensor_mismatch": float(np.nanmean(rho_sensor)),
             "epe_same_region_other_sensor_over_best": float(np.mean(ratio_r)),
             "epe_same_sensor_other_region_over_best": float(np.mean(ratio_s))}
    verdict = "yes" if claim["spearman_region_mismatch"] > claim["spearman_sensor_mismatch"] else "no"
    claim["region_predicts_better"] = verdict == "yes"
    print(f"\nstudy's claim (held-out domain): Spearman(EPE, region differs) {claim['spearman_region_mismatch']:.3f} vs "
          f"Spearman(EPE, sensor differs) {claim['spearman_sensor_mismatch']:.3f}; a same-region other-sensor training "
          f"set gives {claim['epe_same_region_other_sensor_over_best']:.2f}x the best EPE, a same-sensor other-region "
          f"one {claim['epe_same_sensor_other_region_over_best']:.2f}x -> region similarity predicts EPE better: {verdict}")
    print(f"synthetic part: {time.time() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU")
    out.update({"summary": summary, "claim": claim, "settings": vars(args) | {"disp_range": DISP_RANGE},
                "cpu_seconds": time.process_time() - c0})
    return out


def real(args) -> dict | None:
    from rsadapt import zoo
    from rsadapt.api import load_dataset

    if not US3D.is_dir():
        print(f"real part skipped: {US3D} not found")
        return None
    spec = f"us3d:{US3D}"
    crop_spec = f"{spec}?crop={args.real_crop}"
    target = load_dataset(spec, gt=False)
    c0 = time.process_time()
    rows = {}
    for tag in zoo.list_tags():
        model = zoo.load_model(tag, pretrained=True).eval()
        s = model_scores(model, target, max_pairs=len(target), crop=args.real_crop)
        s["epe"] = _epe(model, crop_spec)
        rows[tag] = s
    from rsadapt.recommend import combine

    comb = combine({t: {k: r[k] for k in ("ce", "census", "bounds")} for t, r in rows.items()})
    print(f"\nreal: zoo models on {spec} ({len(target)} tiles, centre {args.real_crop} px crops)")
    print(f"{'model':<22} {'CE px':>7} {'census':>7} {'bounds %':>8} {'combined':>8} {'EPE px':>7}")
    for t, r in sorted(rows.items(), key=lambda kv: kv[1]["epe"]):
        r["combined"] = comb[t]
        print(f"{t:<22} {r['ce']:>7.3f} {r['census']:>7.4f} {100 * r['bounds']:>8.2f} {comb[t]:>8.3f} {r['epe']:>7.3f}")
    epes = [r["epe"] for r in rows.values()]
    out = {"spec": spec, "crop": args.real_crop, "models": rows}
    for key in ("ce", "census", "combined"):
        pred = [r[key] for r in rows.values()]
        out[key] = {"spearman": spearman(pred, epes), "pairwise_agreement": pairwise_agreement(pred, epes)}
        print(f"  {key} ranking vs EPE ranking: Spearman {out[key]['spearman']:.3f}, pairwise agreement "
              f"{out[key]['pairwise_agreement']:.3f} ({len(rows)} models)")
    out["cpu_seconds"] = time.process_time() - c0
    print(f"real part: {out['cpu_seconds']:.0f} s CPU")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 regions x 2 sensors, 20 steps (a smoke run)")
    parser.add_argument("--work", default=str(ROOT / "runs" / "bench_recommend"))
    parser.add_argument("--regions", default="us-suburban,cn-dense,rural")
    parser.add_argument("--sensors", default="wv3,gf7,geoeye")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--crop", type=int, default=96)
    parser.add_argument("--train-pairs", type=int, default=24)
    parser.add_argument("--target-pairs", type=int, default=6)
    parser.add_argument("--profile-pairs", type=int, default=12)
    parser.add_argument("--real-crop", type=int, default=512)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--train-shard", metavar="I/K", help="only train candidates I, I+K, ... and stop (run K "
                        "such workers in parallel, then the benchmark itself reuses their runs)")
    parser.add_argument("--skip-synthetic", action="store_true")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_recommend.json"))
    args = parser.parse_args()
    if args.quick:
        args.regions, args.sensors, args.steps, args.train_pairs = "us-suburban,cn-dense", "wv3,gf7", 20, 8
        args.work = args.work + "_quick"
    torch.set_num_threads(1)
    import cv2

    cv2.setNumThreads(1)
    enc = build_encoder("auto")
    print(f"bench_recommend: {torch.get_num_threads()} thread(s); encoder {enc.name if enc else 'none'}", flush=True)
    part = "real" if args.skip_synthetic else ("synthetic" if args.skip_real else "all")
    result = {"encoder": enc.name if enc else None, f"command_{part}": " ".join(sys.argv)}
    if not args.skip_synthetic:
        result["synthetic"] = synthetic(args, enc)
    if not args.skip_real:
        result["real"] = real(args)
    if not args.quick and not args.train_shard:
        from rsadapt.evaluate import json_ready

        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        # the two parts may run as separate processes (--skip-real / --skip-synthetic): keep the other's
        previous = json.loads(out.read_text()) if out.is_file() else {}
        previous.update(json_ready(result))
        out.write_text(json.dumps(previous, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
