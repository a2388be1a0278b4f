"""The end of a run: the selected weights (lowest criterion, else the last ones), their measured
metrics, and the zoo-ready ``RUN_DIR/final`` (``model.safetensors`` + ``card.json``)."""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

from .checkpoint import load_weights

_CARD_METRICS = ("ce", "val_loss", "epe", "d1", "d1_abs3", "bad1", "bad3")


def _finite(metrics: dict[str, Any]) -> dict[str, Any]:
    # a card is strict JSON: a metric that could not be measured (NaN: no valid pixel) is left out
    return {k: v for k, v in metrics.items() if v is not None and math.isfinite(v)}


def select_and_measure(trainer, best: Path | None) -> dict[str, Any]:
    """Load the selected weights into the model and measure them (every rank takes part)."""
    from .validation import validate

    if best is not None:
        load_weights(trainer.model, best)
        step = trainer.stopper.best_step
    else:
        step = trainer.step
    row = next((r for r in reversed(trainer.history) if r["step"] == step), {})
    metrics: dict[str, Any] = {"selected_step": step, "selected_epoch": row.get("epoch_float"),
                               "val": _finite({k: row.get(k) for k in _CARD_METRICS})}
    if trainer.cfg["data"]["test"]:
        from ..api import load_dataset

        metrics["test"] = {}
        for spec in trainer.cfg["data"]["test"]:
            measured = validate(trainer.model, load_dataset(spec), loss_fn=None, ctx=trainer.ctx, device=trainer.device,
                                batch_size=trainer.cfg["data"]["val_batch_size"], autocast=trainer.autocast,
                                ce_fn=trainer.ce_fn)
            metrics["test"][spec] = _finite(measured)
    return metrics


def _training_info(trainer, stop_reason: str):
    from ..card import Training

    cfg = trainer.cfg
    return Training(data=[cfg["data"]["train"]], manner=cfg["manner"], recipe="",
                    config=copy.deepcopy(cfg), epochs=trainer.epoch + (1 if trainer.step_in_epoch else 0),
                    steps=trainer.step, stop_reason=stop_reason)


def write_final(trainer, metrics: dict[str, Any], stop_reason: str) -> Path:
    """``RUN_DIR/final`` via ``rsadapt.zoo.save_pretrained`` (tag: the run directory's name)."""
    from ..zoo import save_pretrained

    final_dir = trainer.run_dir / "final"
    save_pretrained(trainer.model, final_dir, tag=Path(trainer.run_dir).name,
                    training=_training_info(trainer, stop_reason), metrics=metrics)
    return final_dir
