"""Honest accuracy on the four shared US3D tiles, leave-one-tile-out.

    python benchmarks/bench_accuracy.py [--data ../shared/data/us3d-jax] [--models PATTERN] [--threads 2]
                                        [--no-sgbm] [--tta] [--vshift] [--json OUT]

Protocol. Whatever learns from ground truth never sees the tile it is scored on:
- SGBM's settings are chosen per scored tile on the other three tiles (a small grid, best image-mean EPE);
- a zoo model trained without the shared tiles (its card's training data does not name them) is scored
  as shipped ("zero-shot");
- a recipe that learns from the shared tiles (real-texture pairs, LiDAR) is scored with its fold models
  ``benchmarks/loto/<tag>/<TILE>/zero_shot``, each trained by ``benchmarks/run_loto.py`` with the scored tile
  excluded from every source;
- ``<TILE>/adapted`` is that model after ``rsadapt adapt`` on the scored tile's images alone (no label);
- the field's published US3D models (:mod:`rsadapt.zoo_sources`: DSMNet and its ablations, the authors'
  StereoNet and DenseMapNet) are imported from ``--import-weights`` (the user's copies of the authors'
  files, sha256-checked) into a temporary zoo and scored zero-shot: the four shared tiles are in the
  authors' JAX test split (``--published only`` writes their own README table). Their adapted fold models (``run_loto.py --adapt-from dsmnet.us3d``) are
  derived from weights without a stated licence, so they stay out of git (``.gitignore``).

Prints one table: image-mean and pixel-weighted EPE / D1 / bad-1 (D1 = error > 3 px, as US3D/WHU
papers report; the KITTI variant adds "and > 5 %"), and the CPU time each model took to train
(core-seconds, from the fold folders' ``timing.json``).
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import rsadapt  # noqa: E402
from rsadapt import zoo  # noqa: E402
from rsadapt.classic import estimate_vertical_offset, sgbm  # noqa: E402
from rsadapt.data.realtex import vertical_shift  # noqa: E402
from rsadapt.metrics import MetricAccumulator  # noqa: E402
from rsadapt.model_name import local_dir  # noqa: E402
from rsadapt.tta import predict_with_tta  # noqa: E402

LOTO_DIR = ROOT / "benchmarks" / "loto"
REAL_DIR = ROOT / "benchmarks" / "real"  # run_real.py's models (trained on real unlabelled pairs only)
SHARED_HINT = "us3d-jax"
SGBM_GRID = [dict(block=b, p1=8, p2=p2, uniqueness=u, mode="hh", median=5)
             for b in (5, 7, 9) for p2 in (32, 96) for u in (5, 15)]
SGBM_RANGE = (-32, 32)


def load_tiles(data: str):
    ds = rsadapt.load_dataset(f"us3d:{data}")
    return [ds[i] for i in range(len(ds))]


def shared_tiles_or_none(script: str):
    """The four shared tiles for a benchmark that reads them (one thread unless OMP_NUM_THREADS says
    otherwise), or None after a one-line message when ../shared is absent."""
    import os

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    data = ROOT.parent / "shared" / "data" / "us3d-jax"
    if not data.is_dir():
        print(f"{script}: no shared tiles at {data}", file=sys.stderr)
        return None
    return load_tiles(str(data))


def hwc(t: torch.Tensor) -> np.ndarray:
    return t.numpy().transpose(1, 2, 0)


def score(preds: dict[str, np.ndarray], tiles) -> dict:
    acc = MetricAccumulator()
    for s in tiles:
        tid = s["meta"]["id"]
        if tid in preds:
            acc.update(preds[tid], s["disp"][0].numpy(), image_id=tid)
    return acc.result()


def sgbm_loto(tiles, log) -> tuple[dict[str, np.ndarray], dict]:
    """Per scored tile: the grid setting with the best image-mean EPE on the other tiles."""
    from rsadapt.metrics import compute_metrics

    table = {}  # (setting index, tile) -> (pred, epe)
    for k, params in enumerate(SGBM_GRID):
        for s in tiles:
            d, _ = sgbm(hwc(s["left"]), hwc(s["right"]), SGBM_RANGE, bit_depth=int(s["meta"]["bit_depth"]), **params)
            table[k, s["meta"]["id"]] = (d, compute_metrics(d, s["disp"][0].numpy())["epe"])
    preds, chosen = {}, {}
    ids = [s["meta"]["id"] for s in tiles]
    for tid in ids:
        others = [o for o in ids if o != tid]
        best = min(range(len(SGBM_GRID)), key=lambda k: np.mean([table[k, o][1] for o in others]))
        preds[tid], chosen[tid] = table[best, tid][0], SGBM_GRID[best]
        log(f"  sgbm for {tid}: {SGBM_GRID[best]} (chosen on the other tiles)")
    return preds, chosen


def trained_on_shared(card) -> bool:
    data = " ".join(map(str, (card.training.data if card.training else []) or []))
    return SHARED_HINT in data


def predict_tiles(model, tiles, only=None, tta=()) -> dict[str, np.ndarray]:
    out = {}
    for s in tiles:
        tid = s["meta"]["id"]
        if only is not None and tid not in only:
            continue
        d = predict_with_tta(model, s["left"][None], s["right"][None], tta)
        out[tid] = d[0, 0].numpy()
    return out


def timing(folder: Path) -> float | None:
    f = folder / "timing.json"
    if not f.is_file():
        return None
    return float(json.loads(f.read_text())["cpu_seconds"])


def fold_models(tag: str, tiles, stage: str):
    """{tile: model dir} of stored fold models for ``tag`` (all tiles or none)."""
    dirs = {s["meta"]["id"]: LOTO_DIR / tag / s["meta"]["id"] / stage for s in tiles}
    return dirs if all((d / "card.json").is_file() for d in dirs.values()) else None


def import_published(folder: Path, log) -> None:
    """The known published US3D models found under ``folder``, imported into a temporary zoo (first on
    the search path) so they are scored like any zoo model."""
    import os
    import tempfile

    from rsadapt.utils import sha256_file
    from rsadapt.zoo_import import import_model
    from rsadapt.zoo_sources import SOURCES

    if not folder.is_dir():
        log(f"  {folder}: no published weights to import")
        return
    target = Path(tempfile.mkdtemp(prefix="rsadapt-bench-zoo-"))
    os.environ[zoo.ZOO_PATH_ENV] = os.pathsep.join([str(target)] + [p for p in os.environ.get(zoo.ZOO_PATH_ENV, "").split(os.pathsep) if p])
    for source in SOURCES:
        if not source.tag.endswith(".us3d"):
            continue
        match = [p for p in folder.rglob(source.file) if sha256_file(p) == source.sha256]
        if match:
            import_model(source.tag, match[0], target)
            log(f"  imported {source.tag} from {match[0]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared/data/us3d-jax"))
    ap.add_argument("--models", default="*", help="fnmatch pattern over zoo tags")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-sgbm", action="store_true")
    ap.add_argument("--tta", action="store_true", help="also rows with vflip and lrfill test-time steps")
    ap.add_argument("--vshift", action="store_true", help="also robustness to a vertical offset of the right view")
    ap.add_argument("--json", help="write every row's metrics here")
    ap.add_argument("--readme", action="store_true",
                    help="write the table into README.md between the bench_accuracy markers")
    ap.add_argument("--published", choices=("with", "only", "without"), default="without",
                    help="score the imported published models with the others, alone (their README table), or not")
    ap.add_argument("--tta-models", default="*", help="fnmatch pattern of the zoo tags that get the --tta rows")
    ap.add_argument("--import-weights", default=str(ROOT.parent / "shared/weights"),
                    help="folder with the authors' published files to import and score ('' for none)")
    ap.add_argument("--real", choices=("with", "only", "without"), default="without",
                    help="rows for the models benchmarks/run_real.py trained on real unlabelled pairs "
                         "(benchmarks/real/NAME/final)")
    ap.add_argument("--update-cards", action="store_true",
                    help="record each LOTO row in its zoo card's metrics ('us3d-jax LOTO')")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not Path(args.data).is_dir():
        sys.exit(f"bench_accuracy: {args.data} is not there (the shared US3D tiles); nothing to measure")
    tiles = load_tiles(args.data)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    if args.import_weights and args.published != "without":
        import_published(Path(args.import_weights), log)
    rows: list[tuple[str, dict, str]] = []
    card_rows: dict[str, dict] = {}

    zero = {s["meta"]["id"]: np.zeros(s["disp"].shape[-2:], np.float32) for s in tiles}
    rows.append(("zero prediction", score(zero, tiles), "-"))
    if not args.no_sgbm and args.published != "only" and args.real != "only":
        t0 = time.process_time()
        preds, chosen = sgbm_loto(tiles, log)
        rows.append((f"OpenCV SGBM {SGBM_RANGE}, LR check + fill (LOTO-tuned)", score(preds, tiles),
                     f"tuning {time.process_time() - t0:.0f}"))
        aligned = {}
        for s in tiles:  # the same label-free vertical re-alignment the networks get (+valign)
            tid, bits = s["meta"]["id"], int(s["meta"]["bit_depth"])
            left, right = hwc(s["left"]), hwc(s["right"])
            dy = estimate_vertical_offset(left, right, preds[tid], bit_depth=bits)
            aligned[tid], _ = sgbm(left, vertical_shift(np.ascontiguousarray(right), -dy), SGBM_RANGE,
                                   bit_depth=bits, **chosen[tid])
            log(f"  sgbm +valign {tid}: dy {dy:+.3f}")
        rows.append((f"OpenCV SGBM {SGBM_RANGE}, LR check + fill (LOTO-tuned) +valign", score(aligned, tiles), ""))

    if args.real != "without":
        for final in sorted(REAL_DIR.glob("*/final")):
            info = json.loads((final / "timing.json").read_text()) if (final / "timing.json").is_file() else {}
            how = info.get("manner", "?") + (f", teacher {info['teacher']}" if info.get("teacher") else "")
            where = str(info.get("pairs", "")).split("us3d-unlabelled/")[-1].split("?")[0] or "?"
            recipe = final.parent / "recipe.json"
            loss = json.loads(recipe.read_text()).get("loss") if recipe.is_file() else None
            if loss is not None:  # the ablation runs of the unsupervised loss's robust terms
                how += ", loss " + (json.dumps(loss) if loss else "defaults")
            label = f"{final.parent.name}: {info.get('student', '?')} on real {where} pairs ({how})"
            model = zoo.load_model(local_dir(final), pretrained=True).eval()
            cpu = f"{info['cpu_seconds']:.0f}" if "cpu_seconds" in info else "n/a"
            for steps in [(), ("valign",)]:
                log(f"  {label} {'+'.join(steps) or 'plain'}")
                rows.append((label + (f" +{'+'.join(steps)}" if steps else ""),
                             score(predict_tiles(model, tiles, tta=steps), tiles), cpu if not steps else ""))
    for tag in ([] if args.real == "only" else
                [t for t in zoo.list_tags() if fnmatch.fnmatchcase(t, args.models)]):
        card = rsadapt.ModelCard.load(zoo.resolve(tag) / "card.json")
        if (args.published == "only") != bool(card.provenance):
            continue
        tta = args.tta and fnmatch.fnmatchcase(tag, args.tta_models)
        for stage in ("zero_shot", "adapted"):
            folds = fold_models(tag, tiles, stage)
            if folds is None and stage == "zero_shot":
                if trained_on_shared(card):
                    log(f"  {tag}: trained on the shared tiles and no fold models in {LOTO_DIR / tag}: not scored")
                    break
                log(f"  {tag}: zero-shot (shipped weights)")
                model = zoo.load_model(tag, pretrained=True).eval()
                trained = "(authors' weights)" if card.provenance else "(synthetic only)"
                variants = [(), ("valign",)] + ([("valign", "vflip")] if tta and card.provenance else [])
                for steps in variants:
                    rows.append((f"{tag} zero-shot" + (f" +{'+'.join(steps)}" if steps else ""),
                                 score(predict_tiles(model, tiles, tta=steps), tiles), "" if steps else trained))
                continue
            if folds is None:
                continue
            cpu = [timing(folder) for folder in folds.values()]
            cpu_txt = f"{np.mean(cpu):.0f}/fold" if all(c is not None for c in cpu) else "n/a"
            if card.provenance:  # a published model: adapted to each scored tile alone, label-free
                label = f"{tag} + rsadapt adapt on the tile"
            else:
                label = f"{tag} {'LOTO zero-shot' if stage == 'zero_shot' else 'LOTO + rsadapt adapt'}"
            models = {tid: zoo.load_model(folder, pretrained=True).eval() for tid, folder in folds.items()}
            variants = [(), ("valign",)] + ([("valign", "vflip"), ("valign", "lrfill")] if tta else [])
            for steps in variants:
                log(f"  {tag} {stage} {'+'.join(steps) or 'plain'}")
                preds = {}
                for tid, model in models.items():
                    preds.update(predict_tiles(model, tiles, only={tid}, tta=steps))
                rows.append((label + (f" +{'+'.join(steps)}" if steps else ""), score(preds, tiles),
                             cpu_txt if not steps else ""))
                card_rows.setdefault(tag, {})[stage + ("+" + "+".join(steps) if steps else "")] = rows[-1][1]

    if args.real != "only" and args.published != "only":
        rows += extra_loto_rows(tiles, args, log)

    print(f"US3D JAX tiles: {len(tiles)} from {args.data}; leave-one-tile-out; threads={args.threads}")
    print(f"{'method':<62} {'EPE':>6} {'D1%':>6} {'bad1%':>6} | {'EPE':>6} {'D1%':>6} {'bad1%':>6} | train CPU s")
    print(f"{'':<62} {'image-mean':^20} | {'pixel-weighted':^20} |")
    for name, res, cpu in rows:
        im, px = res["image_mean"], res["pixel"]
        print(f"{name:<62} {im['epe']:6.3f} {100 * im['d1_abs3']:6.2f} {100 * im['bad1']:6.2f} | "
              f"{px['epe']:6.3f} {100 * px['d1_abs3']:6.2f} {100 * px['bad1']:6.2f} | {cpu}")
    print("\n".join(per_tile_lines(rows, markdown=False)))
    if args.vshift:
        vshift_table(tiles, args, log)
    if args.readme:
        write_readme(rows, len(tiles), "published" if args.published == "only" else "real" if args.real == "only" else "")
    if args.update_cards:
        update_cards(card_rows)
    if args.json:
        Path(args.json).write_text(json.dumps({n: r for n, r, _ in rows}, indent=1, default=float))


def extra_loto_rows(tiles, args, log) -> list:
    """LOTO fold models stored under a name that is no zoo tag (a recipe tried without shipping it, e.g.
    ``run_loto.py --init-from``): scored like the zoo's, zero-shot and +valign, with their cost."""
    from rsadapt.zoo_sources import SOURCES

    known = set(zoo.list_tags()) | {source.tag for source in SOURCES}
    rows = []
    for folder in sorted(p for p in LOTO_DIR.iterdir() if p.is_dir()) if LOTO_DIR.is_dir() else []:
        name = folder.name
        if name in known or not fnmatch.fnmatchcase(name, args.models):
            continue
        folds = fold_models(name, tiles, "zero_shot")
        if folds is None:
            continue
        cpu = [timing(f) for f in folds.values()]
        cpu_txt = f"{np.mean(cpu):.0f}/fold" if all(c is not None for c in cpu) else "n/a"
        models = {tid: zoo.load_model(f, pretrained=True).eval() for tid, f in folds.items()}
        for steps in [(), ("valign",)]:
            log(f"  {name} zero_shot {'+'.join(steps) or 'plain'}")
            preds = {}
            for tid, model in models.items():
                preds.update(predict_tiles(model, tiles, only={tid}, tta=steps))
            rows.append((f"{name} LOTO zero-shot" + (f" +{'+'.join(steps)}" if steps else ""), score(preds, tiles),
                         cpu_txt if not steps else ""))
    return rows


def per_tile_lines(rows, markdown: bool) -> list[str]:
    """EPE / D1 of every row on each tile, and for the adapted rows the CE before → after (px) that
    ``rsadapt adapt`` measured on that tile's pair: label-free adaptation can lower CE without lowering EPE."""
    ids = sorted({r["id"] for _, res, _ in rows for r in res["per_image"]})
    head = ["method"] + [f"{t} EPE / D1 %" for t in ids]
    out = (["| " + " | ".join(head) + " |", "|---|" + "---:|" * len(ids)] if markdown else
           ["", "per tile: EPE px / D1 %", "  ".join(head)])
    for name, res, _ in rows:
        per = {r["id"]: r for r in res["per_image"]}
        cells = [f"{per[t]['epe']:.2f} / {100 * per[t]['d1_abs3']:.1f}" if t in per else "-" for t in ids]
        out.append(("| " + " | ".join([name] + cells) + " |") if markdown else "  ".join([name] + cells))
    ce_rows = []
    for name, _, _ in rows:
        tag = name.split(" ")[0]
        reports = {t: LOTO_DIR / tag / t / "adapted" / "adapt_report.json" for t in ids}
        if "adapt" not in name or "+" in name.split("tile")[-1] or not all(p.is_file() for p in reports.values()):
            continue
        ce = {t: json.loads(p.read_text()) for t, p in reports.items()}
        ce_rows.append([f"{tag} CE before → after (px, label-free)"] +
                       [f"{ce[t]['ce_before']:.3f} → {ce[t]['ce_after']:.3f}" for t in ids])
    for cells in ce_rows:
        out.append(("| " + " | ".join(cells) + " |") if markdown else "  ".join(cells))
    return out


COMMANDS = {"": "python benchmarks/bench_accuracy.py --tta --readme",
            "real": "python benchmarks/bench_accuracy.py --real only --readme",
            "published": "python benchmarks/bench_accuracy.py --published only --tta --tta-models 'dsmnet.us3d' --readme"}


def write_readme(rows, n_tiles: int, section: str = "") -> None:
    """The table between ``<!-- bench_accuracy[_SECTION]:start/end -->``: the project's own models, or
    (section ``published``) the imported published ones, each written by its own command."""
    readme = ROOT / "README.md"
    text = readme.read_text()
    name = "bench_accuracy" + (f"_{section}" if section else "")
    start_mark, end_mark = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    if start_mark not in text or end_mark not in text:
        sys.exit(f"bench_accuracy: README.md has no {start_mark} … {end_mark} markers")
    protocol = {"": "leave-one-tile-out",
                "published": "zero-shot: the four tiles are in the authors' test split; + rsadapt adapt: label-free, "
                             "on the scored tile's pair alone",
                "real": "models trained by benchmarks/run_real.py on real *unlabelled* pairs only (none of the four "
                        "tiles, neither their images nor their LiDAR, was read: every tile is unseen)"}[section]
    lines = [start_mark, "",
             f"`{COMMANDS[section]}` on the {n_tiles} shared US3D tiles, {protocol} "
             "(D1: error > 3 px; train CPU: core-seconds, one thread):", "",
             "| method | EPE px | D1 % | bad-1 % | EPE px (pixel-weighted) | D1 % (pw) | bad-1 % (pw) | train CPU s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, res, cpu in rows:
        im, px = res["image_mean"], res["pixel"]
        lines.append(f"| {name} | {im['epe']:.2f} | {100 * im['d1_abs3']:.1f} | {100 * im['bad1']:.1f} | "
                     f"{px['epe']:.2f} | {100 * px['d1_abs3']:.1f} | {100 * px['bad1']:.1f} | {cpu} |")
    if section:
        lines += ["", "Per tile:", ""] + per_tile_lines(rows, markdown=True)
    if section == "real":
        lines += ["", "train CPU s: core-seconds of the teacher's pseudo labels plus the training, one thread."]
    lines += ["", end_mark]
    start, end = text.index(start_mark), text.index(end_mark) + len(end_mark)
    readme.write_text(text[:start] + "\n".join(lines) + text[end:])


def update_cards(card_rows: dict[str, dict]) -> None:
    from rsadapt.card import ModelCard

    for tag, stages in card_rows.items():
        path = zoo.resolve(tag) / "card.json"
        card = ModelCard.load(path)
        entry = {}
        for stage, res in stages.items():
            entry[stage] = {"image_mean": {k: res["image_mean"][k] for k in ("epe", "d1_abs3", "bad1")},
                            "pixel": {k: res["pixel"][k] for k in ("epe", "d1_abs3", "bad1")}}
        card.metrics["us3d-jax LOTO (benchmarks/bench_accuracy.py)"] = entry
        card.save(path)
        print(f"updated {path}", file=sys.stderr)


def vshift_table(tiles, args, log) -> None:
    """EPE of each stored zero-shot fold recipe (and SGBM) when the right view is shifted dy rows."""
    from rsadapt.data.realtex import vertical_shift

    shifts = (-1.5, -0.75, 0.0, 0.75, 1.5)
    print("\nRobustness to a residual vertical offset of the right view (image-mean EPE, px)")
    print(f"{'method':<40} " + " ".join(f"{f'dy={d:+.2f}':>9}" for d in shifts))
    for tag in [t for t in zoo.list_tags() if fnmatch.fnmatchcase(t, args.models)]:
        folds = fold_models(tag, tiles, "zero_shot")
        if folds is None:
            continue
        models = {tid: zoo.load_model(f, pretrained=True).eval() for tid, f in folds.items()}
        line = []
        for dy in shifts:
            preds = {}
            for s in tiles:
                tid = s["meta"]["id"]
                right = torch.from_numpy(vertical_shift(hwc(s["right"]), dy).transpose(2, 0, 1).copy())
                with torch.inference_mode():
                    preds[tid] = models[tid](s["left"][None], right[None]).disparity[0, 0].numpy()
            line.append(score(preds, tiles)["image_mean"]["epe"])
        print(f"{tag:<40} " + " ".join(f"{v:9.3f}" for v in line))


if __name__ == "__main__":
    main()
