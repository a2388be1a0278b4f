"""``evaluate(model, datasets)``: every metric of :mod:`rsadapt.metrics`, pixel-weighted and image-mean,
per dataset, with per-image rows and runtime; optionally the predictions as TIFFs and PNG panels."""
from __future__ import annotations

import math
import re
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..errors import RsadaptError
from ..metrics import MetricAccumulator

# Images up to this many pixels are run whole; larger ones go through the tiler.
DEFAULT_MAX_WHOLE_PIXELS = 2048 * 2048
# The dataset entry of the JSON schema (pred_valid_frac stays in image_mean / per_image rows).
PIXEL_KEYS = ("epe", "d1", "d1_abs3", "bad0.5", "bad1", "bad2", "bad3", "rmse")


def dataset_name(spec_or_dataset, index: int) -> str:
    """A dataset's key in the result: its spec text (or ``spec`` attribute), else ``dataset<i>``."""
    if isinstance(spec_or_dataset, str):
        return spec_or_dataset
    return str(getattr(spec_or_dataset, "spec", "") or getattr(spec_or_dataset, "name", "") or f"dataset{index}")


def open_datasets(datasets: Sequence) -> list[tuple[str, Any]]:
    """``(name, dataset)`` pairs from specs and/or dataset objects; an unknown spec fails before any work."""
    from ..api import load_dataset

    if isinstance(datasets, (str, bytes)) or not isinstance(datasets, Sequence):
        datasets = [datasets]
    if not datasets:
        raise RsadaptError("evaluate: no dataset given (--dataset SPEC)")
    out = []
    for i, item in enumerate(datasets):
        name = dataset_name(item, i)
        ds = load_dataset(item) if isinstance(item, str) else item
        if name in dict(out):
            name = f"{name}#{i}"
        out.append((name, ds))
    return out


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_.") or "dataset"


def _folder_name(dataset: str) -> str:
    """``us3d:../data/us3d-jax?crop=128`` → ``us3d_us3d-jax_crop_128`` (kind, last path part, options)."""
    head, _, query = dataset.partition("?")
    kind, sep, location = head.partition(":")
    base = location.rstrip("/").rsplit("/", 1)[-1] if sep else head
    return _safe_name("_".join(p for p in (kind if sep else "", base, query) if p))


def _first_file(meta: dict) -> Path | None:
    files = str(meta.get("files", "") or "")
    first = files.split(";")[0] if files else ""
    return Path(first) if first else None


class Evaluator:
    """Predicts and scores samples with one model; :func:`evaluate` is the one-call interface."""

    def __init__(self, model, *, device=None, max_whole_pixels: int = DEFAULT_MAX_WHOLE_PIXELS,
                 tile: int | None = None, overlap: int | None = None, progress: bool | None = None,
                 tta=()) -> None:
        from ..predict import DEFAULT_OVERLAP, DEFAULT_TILE
        from ..tta import parse_steps

        self.tta = parse_steps(",".join(tta) if isinstance(tta, (list, tuple)) else tta)
        self.model = model.eval()
        self.device = torch.device(device) if device is not None else next(
            (p.device for p in model.parameters()), torch.device("cpu"))
        self.model.to(self.device)
        self.max_whole_pixels = int(max_whole_pixels)
        self.tile = tile or DEFAULT_TILE
        self.overlap = DEFAULT_OVERLAP if overlap is None else overlap
        self.progress = progress
        self.nonfinite_pixels = 0  # NaN / Inf input pixels seen (treated as nodata)

    def predict(self, left: torch.Tensor, right: torch.Tensor, nodata=None, bit_depth: int = 8) -> np.ndarray:
        """H×W float32 left disparity of one C×H×W raw pair (whole, or tiled when too large)."""
        if tuple(left.shape) != tuple(right.shape):
            raise RsadaptError(f"left and right images differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
        h, w = left.shape[-2:]
        # NaN / Inf input pixels are nodata, pixel by pixel: zeroed before the network (one would spread
        # over the whole prediction), and the left view's ones get no prediction.
        bad_left = bad_right = None
        if left.is_floating_point():
            bad_left = ~torch.isfinite(left).all(dim=0)
            bad_right = ~torch.isfinite(right).all(dim=0)
            if bad_left.any():
                left = left.masked_fill(bad_left[None], 0)
            if bad_right.any():
                right = right.masked_fill(bad_right[None], 0)
            self.nonfinite_pixels += int(bad_left.sum()) + int(bad_right.sum())
        from ..predict.arrays import predict_views

        # whole when small enough, else tiled (the same dispatch as rsadapt.predict on arrays)
        disp = predict_views(self.model, left.numpy().transpose(1, 2, 0), right.numpy().transpose(1, 2, 0),
                             device=self.device, steps=self.tta, nodata=nodata, tile=self.tile, overlap=self.overlap,
                             max_whole_pixels=self.max_whole_pixels, bit_depth=bit_depth)["left"]
        if bad_left is not None and bad_left.any():
            disp = disp.copy()
            disp[bad_left.numpy()] = np.nan
        return disp

    def run_dataset(self, name: str, dataset, *, save_pred: Path | None = None,
                    max_samples: int | None = None) -> dict[str, Any]:
        from tqdm.auto import tqdm

        n = len(dataset) if max_samples is None else min(len(dataset), int(max_samples))
        if n == 0:
            raise RsadaptError(f"dataset {name!r} is empty")
        acc = MetricAccumulator()
        self.nonfinite_pixels = 0
        seconds: list[float] = []
        extras: list[dict] = []
        pred_dir = Path(save_pred) / _folder_name(name) if save_pred is not None else None
        for i in tqdm(range(n), desc=name, unit="img", disable=not self._show_progress()):
            sample = dataset[i]
            if "disp" not in sample:
                raise RsadaptError(f"dataset {name!r} has no ground truth (sample {i}); evaluation needs disparities")
            meta = dict(sample.get("meta", {}))
            image_id = str(meta.get("id", i))
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            start = time.perf_counter()
            pred = self.predict(sample["left"], sample["right"], meta.get("nodata"), int(meta.get("bit_depth", 8) or 8))
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            seconds.append(time.perf_counter() - start)
            pred = pred.astype(np.float32)
            gt = sample["disp"][0].numpy()
            valid = sample["valid"][0].numpy() if "valid" in sample else None
            metrics = acc.update(pred, gt, image_id=image_id, valid=valid)
            extras.append({"seconds": seconds[-1], **{k: meta[k] for k in ("city", "sensor") if k in meta}})
            if pred_dir is not None:
                self._save(pred_dir, image_id, sample, pred, gt, valid, metrics)
        res = acc.result()
        import sys

        if self.nonfinite_pixels:
            print(f"rsadapt: warning: dataset {name!r}: {self.nonfinite_pixels} NaN/Inf input pixel(s) treated as "
                  f"nodata", file=sys.stderr)
        if not res["n_pixels"]:
            print(f"rsadapt: warning: dataset {name!r}: no valid ground-truth pixel in {n} image(s) (all nodata); "
                  f"its metrics are undefined (NaN)", file=sys.stderr)
        entry = {k: res["pixel"][k] for k in PIXEL_KEYS}
        entry.update({"n_images": res["n_images"], "n_pixels": res["n_pixels"], "image_mean": res["image_mean"],
                      "per_image": [{**row, **extra} for row, extra in zip(res["per_image"], extras)],
                      "seconds_per_image": float(np.mean(seconds))})
        return entry

    def _save(self, folder: Path, image_id: str, sample, pred, gt, valid, metrics) -> None:
        from ..io import read_georef, write_disparity_tiff
        from .panels import save_panel

        folder.mkdir(parents=True, exist_ok=True)
        stem = _safe_name(image_id)
        src = _first_file(sample.get("meta", {}))
        georef = read_georef(src) if src is not None and src.suffix.lower() in (".tif", ".tiff") and src.is_file() else {}
        write_disparity_tiff(folder / f"{stem}.tif", pred, nodata=-999.0, georef=georef)
        gt_shown = np.where(valid, gt, np.nan) if valid is not None else gt
        save_panel(folder / f"{stem}.png", sample["left"].numpy(), gt_shown, pred,
                   title=f"{image_id}  EPE {metrics['epe']:.3f}  D1 {100 * metrics['d1']:.2f}%")

    def _show_progress(self) -> bool:
        if self.progress is not None:
            return self.progress
        import sys

        return bool(getattr(sys.stderr, "isatty", lambda: False)())


def model_name(model) -> str:
    card = getattr(model, "card", None)
    return getattr(card, "name", "") or type(model).__name__


def evaluate(model, datasets, *, save_pred=None, max_samples: int | None = None, device=None,
             max_whole_pixels: int = DEFAULT_MAX_WHOLE_PIXELS, tile: int | None = None, overlap: int | None = None,
             progress: bool | None = None, name: str | None = None, tta=()) -> dict[str, Any]:
    """Evaluate ``model`` (an adapted model, or anything :func:`rsadapt.resolver.resolve_model` reads) on each
    dataset.

    Returns ``{"model", "card", "datasets": {NAME: {epe, d1, d1_abs3, bad0.5, bad1, bad2, bad3, rmse,
    n_images, n_pixels, image_mean, per_image, seconds_per_image}}}`` — the pixel-weighted metrics at the
    top, ``image_mean`` the mean of the per-image values (each also with ``pred_valid_frac``), per-image
    rows with ``id``, ``seconds`` and the sample's city / sensor; fractions in [0, 1].
    """
    from ..resolver import resolve_model

    model = resolve_model(model, device=device)
    opened = open_datasets(datasets)
    evaluator = Evaluator(model, device=device, max_whole_pixels=max_whole_pixels, tile=tile, overlap=overlap,
                          progress=progress, tta=tta)
    card = getattr(model, "card", None)
    result: dict[str, Any] = {"model": name or model_name(model), "card": card.to_dict() if card is not None else None,
                              "datasets": {}}
    for ds_name, ds in opened:
        result["datasets"][ds_name] = evaluator.run_dataset(
            ds_name, ds, save_pred=Path(save_pred) if save_pred is not None else None, max_samples=max_samples)
    return result


def json_ready(obj):
    """NaN / inf → None so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return json_ready(obj.item())
    return obj
