"""``rsadapt adapt``: label-free adaptation of a zoo model to a user's own epipolar pairs.

No ground truth is read. The recipe (the one bench_accuracy measured best):

1. the starting model predicts every target pair; the residual vertical parallax is estimated under
   that prediction (census) and the right view re-aligned; the left-right check of the new prediction
   keeps its consistent pixels: a sparse *pseudo disparity* per pair;
2. training pairs: with probability ``real`` a crop of a re-aligned real pair with its pseudo
   disparity as a sparse label (self-training on the target's true radiometry), otherwise a crop of the
   target's own images warped into a right view by a signed field, exact by construction (procedural
   scenes, or the hole-filled pseudo disparity rescaled and shifted) with multi-date radiometry;
3. fine-tuning with batch-norm statistics frozen (batches of 2), with the left-right consistency CE of
   the re-aligned real target pairs as the early stop (the study's criterion): evaluated every
   ``eval_every`` steps, stopping after ``patience`` evaluations without improvement, keeping the
   lowest-CE weights;
4. ``OUT/final`` (a zoo-ready model folder, ``local-dir:OUT/final``) and ``OUT/report.md`` (CE before /
   after, the CE curve).

Nodata pixels of the target (NaN / Inf, a declared nodata value, black borders) are zeroed before the
model sees them and have no pseudo disparity; the NaN / Inf ones are counted in one warning.

``OUT/adapt.json`` records what the run was started with. A run that fails before training has
checkpointed removes what it wrote; a killed or interrupted one is continued with ``resume=True``
(``rsadapt adapt ... --resume``): the finished sources are reused and the training resumes from its last
checkpoint, ending where an uninterrupted run would.
"""
from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .errors import RsadaptError

STATE_FILE = "adapt.json"  # what the run was started with: marks OUT as an adapt run (resumable)
SOURCES_DONE = "sources.json"  # written once every source pair is: the sources are complete
MIN_CROP = 32  # the smallest realtex crop
# the imported real-data model first (when the user imported it), then the shipped ones
PREFERRED_MODELS = ("dsmnet.us3d", "hmsmnet_lite.us3d", "hmsmnet_lite.synth")


@dataclass
class AdaptPlan:
    max_steps: int = 300
    eval_every: int = 50
    patience: int = 2
    lr: float = 5e-5
    real: float = 0.5
    crop: int = 224
    batch_size: int = 2
    val_crop: int = 512
    max_pairs: int = 32
    seed: int = 0


def default_model() -> str:
    from . import zoo

    tags = zoo.list_tags()
    for tag in PREFERRED_MODELS:
        if tag in tags:
            return tag
    if not tags:
        raise RsadaptError("adapt: the zoo has no model; pass --model")
    return tags[0]


def _say(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise RsadaptError(f"adapt: --out {out} is a file, not a folder")
    if out.exists() and any(out.iterdir()):
        if (out / STATE_FILE).is_file() and not (out / "report.json").is_file():
            raise RsadaptError(f"adapt: output folder {out} holds an unfinished adapt run (failed or killed); pass "
                               f"--resume to continue it, or choose a new --out")
        raise RsadaptError(f"adapt: output folder {out} exists and is not empty (choose a new --out)")
    parent = out.parent if out.parent != Path("") else Path(".")
    if not parent.exists():
        raise RsadaptError(f"adapt: parent folder {parent} of --out does not exist")


def _check_resume(out: Path, state: dict) -> None:
    """``out`` holds an unfinished run started with ``state`` (dataset, model, plan)."""
    from .jsonfile import read_json

    if not (out / STATE_FILE).is_file():
        raise RsadaptError(f"adapt: {out} holds no adapt run to resume (no {STATE_FILE}); start it without --resume")
    if (out / "report.json").is_file() and (out / "final").is_dir():
        raise RsadaptError(f"adapt: {out} holds a finished adaptation ({out / 'final'}); nothing to resume")
    saved = read_json(out / STATE_FILE, "adapt state", require_object=True)
    saved_plan, plan = saved.get("plan") or {}, state["plan"]
    changed = [k for k in ("dataset", "model") if saved.get(k) != state[k]]
    changed += [f"--{k.replace('max_steps', 'steps').replace('_', '-')}" for k in plan if saved_plan.get(k) != plan[k]]
    if changed:
        raise RsadaptError(f"adapt: --resume with other settings than {out} was started with (changed: "
                           f"{', '.join(changed)}); rerun with the same ones, or choose a new --out")


def _check_plan(plan: "AdaptPlan") -> None:
    if plan.crop < MIN_CROP:
        raise RsadaptError(f"adapt: --crop must be ≥ {MIN_CROP} px (the smallest training crop), got {plan.crop}")


def warp_margin(max_disp: float) -> int:
    """Columns a warped training crop needs on each side (realtex's margin for ``max_disp``)."""
    from .data.realtex import warp_margin as margin

    return margin(max_disp)


def check_pair_size(ident: str, height: int, width: int, *, crop: int, max_disp: float, tag: str,
                    disp_range) -> None:
    """A one-line error naming the size a target pair needs when it is too small for ``crop``: the warped
    crops take ``crop`` rows and ``crop`` + 2 × the warp margin columns."""
    margin = warp_margin(max_disp)
    need_w = crop + 2 * margin
    if height >= crop and width >= need_w:
        return
    largest = min(height, width - 2 * margin)
    hint = (f"use --crop {largest} or less" if largest >= MIN_CROP else
            f"these pairs are too small for {tag}: use pairs at least {MIN_CROP + 2 * margin}x{MIN_CROP} px "
            f"(width x height), or a model with a narrower range")
    lo, hi = (int(v) for v in disp_range)
    raise RsadaptError(f"adapt: target pair {ident} is {width}x{height} px; --crop {crop} needs pairs at least "
                       f"{need_w}x{crop} px (the crop plus {margin} px each side for warping by up to "
                       f"±{max_disp:g} px, from {tag}'s range {lo}..{hi}); {hint}")


def _nodata_to_zero(image: torch.Tensor) -> tuple[torch.Tensor, int]:
    """C×H×W ``image`` with every pixel that has a NaN / Inf band zeroed in all bands, and their number."""
    bad = ~torch.isfinite(image).all(dim=0, keepdim=True)
    count = int(bad.sum())
    return (image.masked_fill(bad, 0) if count else image), count


def write_sources(dataset, model, folder: Path, *, max_pairs: int, quiet: bool,
                  check_size=None) -> tuple[list[str], list[float]]:
    """Copy the target pairs into a US3D-layout folder — the right view re-aligned by the residual
    vertical parallax found under the model's prediction — with the model's left-right consistent
    prediction as ``_LEFT_DSP`` (NaN elsewhere, and on the left view's nodata): the pseudo height field
    realtex warps with and the sparse pseudo label of the real crops. NaN / Inf pixels are nodata: zeroed
    (the fill value) before the model sees them, counted in one warning. ``check_size(ident, h, w)`` may
    refuse a pair before any work on it. Returns the pair ids and the vertical offsets found."""
    from .classic import lr_check
    from .io import write_tiff
    from .tta import align_right

    folder.mkdir(parents=True, exist_ok=True)
    ids, shifts = [], []
    n = min(len(dataset), max_pairs)
    nonfinite, pixels, bad_pairs = 0, 0, []
    for i in range(n):
        sample = dataset[i]
        ident = "".join(c if c.isalnum() else "_" for c in str(sample["meta"]["id"]))[:80] or f"pair{i:04d}"
        ident = f"P{i:04d}_{ident}"
        if check_size is not None:
            check_size(ident, *sample["left"].shape[-2:])
        bit_depth = int(sample["meta"].get("bit_depth", 8) or 8)
        sample["left"], bad_l = _nodata_to_zero(sample["left"])
        sample["right"], bad_r = _nodata_to_zero(sample["right"])
        nonfinite += bad_l + bad_r
        pixels += 2 * sample["left"].shape[-2] * sample["left"].shape[-1]
        if bad_l + bad_r:
            bad_pairs.append(ident)
        left = sample["left"][None]
        right, (dy,) = align_right(model, left, sample["right"][None], bit_depth)
        with torch.inference_mode():
            d_left = model(left, right).disparity[0, 0].numpy()
            d_right = model.predict_right(left, right).disparity[0, 0].numpy()
        ok = lr_check(d_left, d_right, threshold=1.0)
        has_data = (sample["left"] != 0).any(dim=0).numpy()  # nodata (zeroed) pixels get no pseudo label
        pseudo = np.where(ok & has_data, d_left, np.nan)
        sample["right"] = right[0]
        dtype = np.uint16 if int(sample["meta"].get("bit_depth", 8)) > 8 else np.uint8
        to_img = lambda t: np.clip(np.rint(t.numpy().transpose(1, 2, 0)), 0, np.iinfo(dtype).max).astype(dtype)  # noqa: E731
        write_tiff(folder / f"{ident}_LEFT_RGB.tif", to_img(sample["left"]))
        write_tiff(folder / f"{ident}_RIGHT_RGB.tif", to_img(sample["right"]))
        write_tiff(folder / f"{ident}_LEFT_DSP.tif", pseudo.astype(np.float32))
        ids.append(ident)
        shifts.append(float(dy))
        _say(f"adapt: pair {i + 1}/{n} ({ident}): vertical offset {dy:+.3f} rows, {100 * ok.mean():.0f}% of the "
             f"prediction left-right consistent", quiet)
    if nonfinite:  # one line for the whole target, as predict does for an image
        where = bad_pairs[0] if len(bad_pairs) == 1 else f"{len(bad_pairs)} pairs ({bad_pairs[0]}, ...)"
        print(f"rsadapt: warning: adapt: {getattr(dataset, 'spec', 'target')}: {nonfinite} NaN/Inf pixel(s) of "
              f"{pixels} in {where} treated as nodata", file=sys.stderr, flush=True)
    return ids, shifts


def run_adaptation(dataset_spec: str, out_dir: str | Path, *, model_tag: str | None = None,
                   plan: AdaptPlan | None = None, quiet: bool = False, resume: bool = False,
                   teacher: str | None = None) -> Path:
    """Run the adaptation; returns ``OUT/final``. ``resume``: continue the unfinished run in ``out_dir``
    (started with the same dataset, model and plan). ``teacher``: a zoo model whose left-right consistent
    predictions are the pseudo labels (:mod:`rsadapt.teacher`); the CE stop stays on the student.

    The student is loaded and verified once, for the target's band count (and, for its pseudo labels, bit
    depth), before anything is written, and handed to the trainer (:func:`_rebuilt`)."""
    from . import zoo
    from .api import load_dataset
    from .card import ModelCard
    from .resolver import load_trained

    plan = plan or AdaptPlan()
    _check_plan(plan)
    out = Path(out_dir)
    tag = model_tag or default_model()
    state = {"dataset": dataset_spec, "model": tag, "plan": asdict(plan)}
    if teacher:
        state["teacher"] = teacher
    if resume:
        _check_resume(out, state)
    else:
        _check_out(out)
    card = ModelCard.load(zoo.resolve(tag) / "card.json")  # an unknown tag fails here, before any write
    target = load_dataset(dataset_spec, gt=False)
    if len(target) == 0:
        raise RsadaptError(f"adapt: {dataset_spec} holds no pair")
    first = target[0]
    bands, bits = int(first["left"].shape[0]), int(first["meta"].get("bit_depth", 8) or 8)
    labeller = None
    if teacher:  # checked before any write: unknown, too narrow a range, bands it cannot read
        from .teacher import load_teacher

        labeller = load_teacher(teacher, card, bands=bands, bit_depth=bits)
    student = load_trained(tag, in_chans=bands, bit_depth=None if labeller else bits).eval()
    dmin, dmax = (float(v) for v in card.disp_range)
    max_disp = max(4.0, min(abs(dmin), abs(dmax)) - 4.0)
    created = not out.exists()
    try:
        on_final = (lambda final: _record_teacher(final, labeller.card)) if labeller is not None else None
        return _run(out, state, target, student, labeller.model if labeller else student, tag, card, plan, max_disp,
                    quiet=quiet, resume=resume, on_final=on_final)
    except BaseException:
        if not resume:
            _undo_fresh(out, created)
        raise


def _rebuilt(student):
    """What the trainer fine-tunes, made where it would load its own model (after seeding the run): the
    student's network rebuilt from its card and given the weights loaded (and verified) once. Being built
    at that point, the network draws the random numbers the trainer's own load drew, so a network with
    dropout trains bit-identically; it normalises as its card says (a bit-depth stretch the pseudo labels
    needed is not trained with)."""
    from .adapter.model import build_from_card

    def build():
        model = build_from_card(student.card)
        model.network.load_state_dict(student.network.state_dict(), strict=True)
        model.zoo_dir = student.zoo_dir
        return model

    return build


def _record_teacher(final: Path, teacher_card) -> None:
    """The adapted card names its teacher and carries the teacher's terms over to the weights."""
    from .card import ModelCard
    from .teacher import student_license, teacher_provenance

    path = final / "card.json"
    card = ModelCard.load(path)
    card.provenance = {**(card.provenance or {}), "teacher": teacher_provenance(teacher_card)}
    card.license = student_license(teacher_card, card.license)
    card.training.manner = "teacher"  # supervised by the teacher's pseudo labels
    card.save(path)


def _undo_fresh(out: Path, created: bool) -> None:
    """A fresh run that failed (or was interrupted) before its training checkpointed removes what it wrote —
    everything in ``out``, which was empty — so the same command can simply be run again; one with a
    checkpoint is kept for ``--resume``."""
    from .train.checkpoint import list_checkpoints

    if not out.is_dir() or list_checkpoints(out / "run"):
        return
    for child in list(out.iterdir()):
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            child.unlink(missing_ok=True)
    if created:
        try:
            out.rmdir()
        except OSError:
            pass


def _sources(out: Path, target, model, plan: AdaptPlan, check_size, *, quiet: bool, resume: bool):
    """The pair ids and vertical offsets of ``out/sources``: the finished ones of an earlier try on
    ``resume``, else written afresh (a half-written folder replaced)."""
    from .jsonfile import read_json
    from .utils import atomic_write_text

    done = out / SOURCES_DONE
    if resume and done.is_file():
        saved = read_json(done, "adapt sources", require_object=True)
        if isinstance(saved.get("pairs"), list) and isinstance(saved.get("vertical_offsets"), list):
            return list(saved["pairs"]), [float(v) for v in saved["vertical_offsets"]]
    if (out / "sources").exists():
        shutil.rmtree(out / "sources")
    ids, shifts = write_sources(target, model, out / "sources", max_pairs=plan.max_pairs, quiet=quiet,
                                check_size=check_size)
    atomic_write_text(done, json.dumps({"pairs": ids, "vertical_offsets": shifts}, indent=1) + "\n")
    return ids, shifts


def _run(out: Path, state: dict, target, student, labeller, tag: str, card, plan: AdaptPlan, max_disp: float, *,
         quiet: bool, resume: bool, on_final=None) -> Path:
    from .model_name import local_dir
    from .train import run_training
    from .train.checkpoint import list_checkpoints
    from .utils import atomic_write_text

    dataset_spec = state["dataset"]
    t0 = time.time()
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / STATE_FILE, json.dumps(state, indent=1) + "\n")

    def check_size(ident, height, width):
        check_pair_size(ident, int(height), int(width), crop=plan.crop, max_disp=max_disp, tag=tag,
                        disp_range=card.disp_range)

    ids, shifts = _sources(out, target, labeller, plan, check_size, quiet=quiet, resume=resume)
    # CE on the real pairs as re-aligned (the ones the model is adapted to; the pseudo labels are ignored)
    val_spec = f"us3d:{(out / 'sources').resolve()}?gt=0&crop={plan.val_crop}"
    _say(f"adapt: {tag}, {len(ids)} target pair(s); training (the CE of step 0 is the start model's)", quiet)
    train_spec = (f"realtex:{(out / 'sources').resolve()}:100000:{plan.seed}?size={plan.crop}&field=mix"
                  f"&real={plan.real:g}&max_disp={max_disp:g}&vshift=1.5")
    config = {
        "model": {"arch": tag, "freeze_bn": True},
        "data": {"train": train_spec, "val": val_spec, "crop": None, "batch_size": plan.batch_size, "flip": True},
        "manner": "supervised",
        "optim": {"preset": "custom", "lr": plan.lr, "schedule": "constant", "grad_clip": 5.0},
        "epochs": max(1, math.ceil(plan.max_steps / plan.eval_every)),
        "steps_per_epoch": plan.eval_every,
        "max_steps": plan.max_steps,
        "seed": plan.seed,
        "early_stop": {"criterion": "consistency", "patience": plan.patience, "eval_at_start": True},
        "log": {"quiet": True},
    }
    run_dir = out / "run"
    result = run_training(config, run_dir, resume=resume and bool(list_checkpoints(run_dir)), quiet=True,
                          model=_rebuilt(student))
    final = out / "final"
    if result.final_dir and Path(result.final_dir).exists():
        if final.exists():  # an earlier try stopped between moving it and writing the report
            shutil.rmtree(final)
        Path(result.final_dir).rename(final)
    if on_final is not None and final.is_dir():
        on_final(final)
    history = [h for h in result.history if h.get("ce") is not None]
    # the trainer evaluates the start model first (eval_at_start): its CE is the "before"
    ce_before = history[0]["ce"] if history and history[0]["step"] == 0 else float("nan")
    ce_after = min(h["ce"] for h in history) if history else float("nan")
    seconds = time.time() - t0
    report = {"model": tag, "teacher": state.get("teacher"), "dataset": dataset_spec, "pairs": ids, "vertical_offsets": shifts,
              "ce_before": ce_before, "ce_after": ce_after,
              "best_step": result.best_step, "steps": result.steps, "stop_reason": result.stop_reason,
              "seconds": seconds, "threads": torch.get_num_threads(), "plan": asdict(plan),
              "ce_curve": [(h["step"], h["ce"]) for h in history]}
    taught = f" (pseudo labels from the teacher {state['teacher']})" if state.get("teacher") else ""
    lines = [f"# rsadapt adapt: {tag} on {dataset_spec}{taught}", "",
             f"- pairs: {len(ids)}; steps run: {result.steps}; stop: {result.stop_reason}; "
             f"kept step {result.best_step}", f"- wall time: {seconds / 60:.1f} min on {torch.get_num_threads()} thread(s)",
             f"- CE (left-right consistency on the real target pairs, px): before **{ce_before:.3f}**, "
             f"after **{ce_after:.3f}**", "", "| step | CE |", "|---:|---:|"]
    lines += [f"| {s} | {c:.3f} |" for s, c in report["ce_curve"]]
    lines += ["", f"Load the adapted model as `{local_dir(final)}`; training curves: `{run_dir / 'curves.png'}`."]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    atomic_write_text(out / "report.json", json.dumps(report, indent=1))  # last: the run is finished
    _say(f"adapt: CE {ce_before:.3f} -> {ce_after:.3f} in {seconds / 60:.1f} min; model {final}", quiet)
    return final
