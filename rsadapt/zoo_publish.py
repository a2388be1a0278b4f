"""Publish a trained model into a zoo folder: store the weights (fp16 if asked), then measure the
metrics with ``rsadapt.evaluate`` on the *stored* weights and record them in the card, so a card's
numbers always describe exactly the file next to it."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from .errors import RsadaptError


def publish(source: str | Path, zoo_dir: str | Path, *, tag: str, datasets: Sequence[str] = (),
            dtype: str = "float16", manner: str | None = None, recipe: str | None = None,
            description: str | None = None, max_samples: int | None = None, progress: bool = False) -> Path:
    from . import zoo
    from .card import ModelCard
    from .evaluate import evaluate

    source = Path(str(source).removeprefix("local-dir:"))
    card = zoo.verify_dir(source)
    model = zoo.load_model(f"local-dir:{source}", pretrained=True)
    training = card.training
    if manner is not None:
        training.manner = manner
    if recipe is not None:
        training.recipe = recipe
    target = Path(zoo_dir) / f"{card.arch}.{tag}"
    if target.exists() and not (target / zoo.CARD_FILE).is_file():
        raise RsadaptError(f"{target}: exists and is not a zoo model folder")
    zoo.save_pretrained(model, target, tag=tag, training=training, metrics={}, dtype=dtype,
                        description=description if description is not None else card.description,
                        source=card.source or "trained by rsadapt")
    stored = zoo.load_model(f"local-dir:{target}", pretrained=True).eval()
    metrics: dict[str, Any] = {"train_history": _history_summary(card.metrics)}
    if datasets:
        result = evaluate(stored, list(datasets), max_samples=max_samples, progress=progress)
        for name, ds in result["datasets"].items():
            metrics[name] = {k: ds[k] for k in ("epe", "d1", "d1_abs3", "bad1", "bad2", "bad3", "rmse",
                                                "n_images", "n_pixels", "seconds_per_image")}
            metrics[name]["image_mean"] = {k: ds["image_mean"].get(k) for k in ("epe", "d1", "d1_abs3")}
    final = ModelCard.load(target / zoo.CARD_FILE)
    final.metrics = metrics
    final.save(target / zoo.CARD_FILE)  # the weights file (and its hash) is unchanged
    zoo.verify_dir(target)
    return target


def _history_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """Keep the training run's own validation record (selected step, val metrics) under one key; a
    model published before (a zoo folder as the source) already has it under ``train_history``."""
    if isinstance(metrics.get("train_history"), dict):
        return metrics["train_history"]
    return {k: v for k, v in metrics.items() if not str(k).startswith("test")}
