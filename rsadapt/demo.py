"""``rsadapt demo``: the main job on a fresh machine, nothing downloaded.

1. generate a small synthetic target domain unlike the zoo model's pretraining presets: a sensor with a
   finer ground sampling distance (0.18 m instead of 0.31–0.5 m, so disparities are larger), a softer
   MTF and more noise, and multi-date changes between the views (gain/gamma, seasonal vegetation);
2. load a zoo model and evaluate it on held-out target pairs;
3. fine-tune it **unsupervised** (no ground truth read) with the left-right consistency early stop;
4. evaluate the lowest-CE model again and write ``report.md`` with the before/after table, the CE and
   loss curves and PNG panels.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import RsadaptError
from .model_name import local_dir

DEFAULT_MODEL = "pasmnet_lite.synth"
# Pretraining used WorldView-3 / SuperView-like sensors (GSD 0.31–0.5 m) with consistent radiometry.
TARGET_PRESET = "rural,us-suburban+wv3"
TARGET_OPTIONS = "gsd=0.18&blur=1.2&noise=0.03&gain=0.2&gamma=0.15&season=1"


@dataclass(frozen=True)
class DemoPlan:
    size: int
    n_train: int
    n_val: int
    n_test: int
    crop: int
    batch_size: int
    epochs: int
    steps_per_epoch: int
    lr: float


FULL = DemoPlan(size=160, n_train=16, n_val=4, n_test=6, crop=128, batch_size=2, epochs=8, steps_per_epoch=8, lr=2e-4)
QUICK = DemoPlan(size=128, n_train=8, n_val=3, n_test=3, crop=96, batch_size=2, epochs=3, steps_per_epoch=5, lr=2e-4)


def target_spec(count: int, seed: int, size: int, *, gt: bool = True) -> str:
    spec = f"synth:{TARGET_PRESET}:{count}:{seed}?size={size}&{TARGET_OPTIONS}&cache=1"
    return spec if gt else spec + "&gt=0"


def _say(message: str, quiet: bool) -> None:
    if not quiet:
        print(message, file=sys.stderr, flush=True)


def run_demo(out_dir: str | Path = "demo-out", *, quick: bool = False, model: str = DEFAULT_MODEL, seed: int = 0,
             quiet: bool = False) -> Path:
    from . import zoo
    from .evaluate import evaluate
    from .train import run_training

    plan = QUICK if quick else FULL
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RsadaptError(f"{out}: exists and is not a folder; choose another --out")
    blocker = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise RsadaptError(f"{out}: cannot be created, {blocker} is a file; choose another --out")
    if out.exists() and any(out.iterdir()) and not (out / "report.md").exists():
        raise RsadaptError(f"{out}: exists and is not a previous demo output; choose another --out")
    t0 = time.perf_counter()

    _say(f"[1/4] loading zoo model {model}", quiet)
    net = zoo.load_model(model, pretrained=True)  # a bad tag fails before anything is touched on disk
    if out.exists():
        shutil.rmtree(out)  # a previous demo run: replace it whole
    out.mkdir(parents=True, exist_ok=True)
    dmin, dmax = net.disp_range
    train_spec = target_spec(plan.n_train, 10_000 + seed, plan.size, gt=False)
    val_spec = target_spec(plan.n_val, 20_000 + seed, plan.size)
    test_spec = target_spec(plan.n_test, 30_000 + seed, plan.size)

    _say(f"[2/4] evaluating before adaptation on {plan.n_test} held-out target pairs", quiet)
    before = evaluate(net, [test_spec], save_pred=out / "before", progress=not quiet, name=f"{model} (before)")

    _say(f"[3/4] unsupervised adaptation on {plan.n_train} unlabelled target pairs, consistency early stop", quiet)
    config = {
        "model": {"arch": model},
        "data": {"train": train_spec, "val": val_spec, "crop": [plan.crop, plan.crop],
                 "batch_size": plan.batch_size, "flip": True},
        "manner": "unsupervised",
        "optim": {"preset": "custom", "lr": plan.lr, "schedule": "constant"},
        "epochs": plan.epochs, "steps_per_epoch": plan.steps_per_epoch, "seed": seed,
        "early_stop": {"criterion": "consistency", "patience": 0},
        "log": {"quiet": quiet},
    }
    result = run_training(config, out / "run", quiet=quiet)
    adapted = zoo.load_model(local_dir(result.final_dir), pretrained=True)

    _say("[4/4] evaluating the lowest-CE model", quiet)
    after = evaluate(adapted, [test_spec], save_pred=out / "after", progress=not quiet, name=f"{model} (adapted)")

    report = _report(model, plan, (dmin, dmax), before, after, result, out, time.perf_counter() - t0,
                     test_spec, train_spec)
    path = out / "report.md"
    path.write_text(report)
    (out / "summary.json").write_text(json.dumps(_summary(before, after, result), indent=2) + "\n")
    print(path)
    return path


def _only(result: dict[str, Any]) -> dict[str, Any]:
    return next(iter(result["datasets"].values()))


def _summary(before, after, result) -> dict[str, Any]:
    b, a = _only(before), _only(after)
    keys = ("epe", "d1", "d1_abs3", "bad1", "bad3", "rmse")
    return {"before": {k: b[k] for k in keys}, "after": {k: a[k] for k in keys},
            "stop_epoch": result.stop_epoch, "stop_reason": result.stop_reason, "best_step": result.best_step,
            "history": [{k: h.get(k) for k in ("step", "epoch", "loss", "ce", "epe", "d1")} for h in result.history]}


def _panels(out: Path) -> list[str]:
    rows = []
    for png in sorted((out / "after").rglob("*.png"))[:3]:
        twin = out / "before" / png.relative_to(out / "after")
        if twin.exists():
            rows.append(f"| ![before]({twin.relative_to(out)}) | ![after]({png.relative_to(out)}) |")
    return rows


def _report(model, plan, disp_range, before, after, result, out: Path, seconds: float, test_spec, train_spec) -> str:
    b, a = _only(before), _only(after)

    def row(name, m):
        return (f"| {name} | {m['epe']:.3f} | {100 * m['d1']:.2f} | {100 * m['d1_abs3']:.2f} | "
                f"{100 * m['bad1']:.2f} | {m['rmse']:.3f} |")

    ce = [(h["epoch"], h.get("ce")) for h in result.history if h.get("ce") is not None]
    lines = [
        "# rsadapt demo: unsupervised adaptation to a new satellite domain", "",
        f"Model **{model}** (range [{disp_range[0]}, {disp_range[1]}) px), pretrained on synthetic "
        "WorldView-3 / SuperView-like pairs (GSD 0.31–0.5 m), adapted without ground truth to a synthetic "
        "sensor with a 0.18 m GSD (larger disparities), a softer MTF, more noise and multi-date radiometric "
        "and seasonal changes between the views.", "",
        f"- target (unlabelled training): `{train_spec}`",
        f"- held-out evaluation: `{test_spec}`",
        f"- stop: **{result.stop_reason}** after epoch {result.stop_epoch}; kept the lowest-CE model "
        f"(step {result.best_step})",
        f"- wall time: {seconds:.0f} s", "",
        "| model | EPE (px) | D1 (%) | D1 >3px (%) | bad-1 (%) | RMSE (px) |", "|---|---:|---:|---:|---:|---:|",
        row("before adaptation", b), row("after unsupervised adaptation", a), "",
        f"EPE change: {a['epe'] - b['epe']:+.3f} px ({100 * (a['epe'] - b['epe']) / b['epe']:+.1f}%).", "",
        "## Consistency error (CE) per evaluation", "",
        "| epoch | CE (px) |", "|---:|---:|", *[f"| {e} | {c:.4f} |" for e, c in ce], "",
        "![curves](run/curves.png)", "",
        "## Panels (left | ground truth | prediction | signed error)", "",
        "| before | after |", "|---|---|", *_panels(out), "",
    ]
    return "\n".join(lines)
