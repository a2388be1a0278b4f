"""Publish a trained model into a zoo folder: store the weights (fp16 if asked), then measure the
metrics with ``rsadapt.evaluate`` on the *stored* weights and record them in the card, so a card's
numbers always describe exactly the file next to it."""
from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Sequence

from .errors import RsadaptError
from .model_name import local_dir, parse_model_name

# a tag is one path component: letters, digits, '_', '-', '+' (the model is then ARCH.TAG)
TAG_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_+-]{0,63}$")


def check_tag(tag: str) -> str:
    if not isinstance(tag, str) or not TAG_PATTERN.match(tag):
        raise RsadaptError(f"zoo publish: tag {tag!r} is not a tag (1-64 characters: letters, digits, '_', '-', "
                           f"'+', starting with a letter or digit; no '.', '/' or spaces)")
    return tag


def install(staged: Path, target: Path, *, force: bool) -> Path:
    """Move a complete, verified model folder ``staged`` to ``target`` under a lock on the zoo folder: an
    existing model is refused without ``force``, and with it is replaced only once the new one is in
    place (a concurrent publish of the same tag waits, then finds it and refuses)."""
    from . import zoo

    try:
        import fcntl
    except ImportError:  # Windows: no advisory lock; the existence check and the rename still apply
        fcntl = None
    lock_path = target.parent / ".rsadapt-zoo.lock"  # one per zoo folder, left in place (hidden, no card)
    with open(lock_path, "w") as lock:
        if fcntl is not None:
            fcntl.flock(lock, fcntl.LOCK_EX)
        if target.exists() and not (target / zoo.CARD_FILE).is_file():
            raise RsadaptError(f"{target}: exists and is not a zoo model folder")
        if target.exists() and not force:
            raise RsadaptError(f"{target}: a model is already published under this tag (give --force to replace it)")
        old = None
        if target.exists():
            old = staged.parent / "previous"
            target.rename(old)
        try:
            staged.rename(target)
        except OSError:
            if old is not None:
                old.rename(target)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    return target


def publish(source: str | Path, zoo_dir: str | Path, *, tag: str, datasets: Sequence[str] = (),
            dtype: str = "float16", manner: str | None = None, recipe: str | None = None,
            description: str | None = None, max_samples: int | None = None, progress: bool = False,
            force: bool = False) -> Path:
    """Everything is checked (tag, source model, datasets, target) before anything is written; the model
    is written and measured in a staging folder beside the target and moved into place complete."""
    from . import zoo
    from .api import load_dataset
    from .card import MANNERS
    from .utils import OutputError, ensure_folder, os_reason

    check_tag(tag)
    if manner is not None and manner not in MANNERS:
        raise RsadaptError(f"zoo publish: --manner {manner!r} not one of {', '.join(MANNERS)}")
    parsed = parse_model_name(source)
    source = parsed.path if parsed.explicit else Path(source)
    card = zoo.verify_dir(source)
    model = zoo.load_model(local_dir(source), pretrained=True)
    for spec in datasets:  # a bad spec fails here, before any write
        load_dataset(spec)
    training = card.training
    if manner is not None:
        training.manner = manner
    if recipe is not None:
        training.recipe = recipe
    target = Path(zoo_dir) / f"{card.arch}.{tag}"
    if target.exists() and not (target / zoo.CARD_FILE).is_file():
        raise RsadaptError(f"{target}: exists and is not a zoo model folder")
    if target.exists() and not force:
        raise RsadaptError(f"{target}: a model is already published under this tag (give --force to replace it)")
    ensure_folder(Path(zoo_dir), "zoo")
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.publish-", dir=zoo_dir))
    except OSError as exc:
        raise OutputError(f"zoo publish: cannot write {target}: {os_reason(exc)}") from None
    try:
        return _publish_into(staging / "model", target, model, card, tag=tag, training=training, dtype=dtype,
                             description=description, datasets=datasets, max_samples=max_samples,
                             progress=progress, force=force)
    except OutputError as exc:  # a full disk while staging: name the target, not the staging folder removed below
        reason = str(exc).rsplit(": ", 1)[-1]
        raise OutputError(f"zoo publish: cannot write {target}: {reason} (nothing was replaced)") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _publish_into(staged: Path, target: Path, model, card, *, tag, training, dtype, description, datasets,
                  max_samples, progress, force) -> Path:
    from . import zoo
    from .card import ModelCard
    from .evaluate import evaluate

    zoo.save_pretrained(model, staged, tag=tag, training=training, metrics={}, dtype=dtype,
                        description=description if description is not None else card.description,
                        source=card.source or "trained by rsadapt")
    stored = zoo.load_model(local_dir(staged), pretrained=True).eval()
    metrics: dict[str, Any] = {"train_history": _history_summary(card.metrics)}
    if datasets:
        result = evaluate(stored, list(datasets), max_samples=max_samples, progress=progress)
        for name, ds in result["datasets"].items():
            metrics[name] = {k: ds[k] for k in ("epe", "d1", "d1_abs3", "bad1", "bad2", "bad3", "rmse",
                                                "n_images", "n_pixels", "seconds_per_image")}
            metrics[name]["image_mean"] = {k: ds["image_mean"].get(k) for k in ("epe", "d1", "d1_abs3")}
    final = ModelCard.load(staged / zoo.CARD_FILE)
    final.metrics = metrics
    final.save(staged / zoo.CARD_FILE)  # the weights file (and its hash) is unchanged
    zoo.verify_dir(staged)
    return install(staged, target, force=force)


def _history_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """Keep the training run's own validation record (selected step, val metrics) under one key; a
    model published before (a zoo folder as the source) already has it under ``train_history``."""
    if isinstance(metrics.get("train_history"), dict):
        return metrics["train_history"]
    return {k: v for k, v in metrics.items() if not str(k).startswith("test")}
