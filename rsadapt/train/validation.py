"""Validation during training: consistency error (no ground truth read), validation loss, and EPE/D1
when the validation set has ground truth. For the loss and EPE/D1 each rank evaluates every W-th sample
and the additive sums are reduced (pixel-weighted EPE/D1; loss weighted by samples)."""
from __future__ import annotations

import contextlib
import math
from typing import Callable

import torch
from torch.utils.data import DataLoader, Subset

from .data import collate
from ..parallel import DistContext


def _ce_default() -> Callable:
    from ..losses import dataset_consistency_error

    return dataset_consistency_error


@torch.no_grad()
def validate(model: torch.nn.Module, dataset, *, loss_fn: Callable | None, ctx: DistContext,
             device: torch.device, batch_size: int = 1, max_samples: int | None = None,
             want_ce: bool = True, ce_fn: Callable | None = None, autocast=None,
             loss_needs_gt: bool = False) -> dict[str, float]:
    """Metrics of ``model`` (eval mode) on ``dataset``: ``ce``, ``val_loss``, ``epe``, ``d1``,
    ``d1_abs3``, ``bad3`` — each present only when it could be computed."""
    # the additive sums behind every metric (rsadapt.metrics), so ranks can simply add theirs
    from ..metrics import SUM_KEYS, finalize, metric_sums

    n = len(dataset) if max_samples is None else min(len(dataset), int(max_samples))
    shard = Subset(dataset, range(ctx.rank, n, ctx.world_size))
    autocast = autocast or contextlib.nullcontext
    was_training = model.training
    model.eval()
    totals = {"ce_w": 0.0, "ce_n": 0.0, "loss_w": 0.0, "loss_n": 0.0}
    pixel_sums: dict[str, float] = {}
    try:
        if want_ce and ctx.is_main:
            # CE is pixel-weighted over the whole set, which per-rank means cannot reproduce: rank 0
            # measures it alone, so the stop decision is exactly a single-process run's
            whole = Subset(dataset, range(n))
            ce = (ce_fn or _ce_default())(model, whole, batch_size=batch_size, device=device)
            totals["ce_w"], totals["ce_n"] = float(ce), 1.0
        loader = DataLoader(shard, batch_size=batch_size, shuffle=False, collate_fn=collate)
        for batch in loader:
            batch = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
            with autocast():
                has_gt = "disp" in batch
                if loss_fn is not None and (has_gt or not loss_needs_gt):
                    result = loss_fn(model, batch)
                    total = float(result.total)
                    if math.isfinite(total):
                        totals["loss_w"] += total * len(batch["left"])
                        totals["loss_n"] += len(batch["left"])
                    pred = result.output.disparity if result.output is not None else None
                else:
                    pred = None
                if has_gt:
                    if pred is None:
                        pred = model(batch["left"], batch["right"]).disparity
                    sums = metric_sums(pred.float(), batch["disp"], valid=batch["valid"])
                    for k, v in sums.items():
                        pixel_sums[k] = pixel_sums.get(k, 0.0) + v
    finally:
        model.train(was_training)
    flags = [1.0 if pixel_sums else 0.0]
    reduced = ctx.all_sum([totals["ce_w"], totals["ce_n"], totals["loss_w"], totals["loss_n"]] + flags)
    out: dict[str, float] = {}
    if reduced[1]:
        out["ce"] = reduced[0] / reduced[1]
    if reduced[3]:
        out["val_loss"] = reduced[2] / reduced[3]
    if reduced[4]:
        # ranks without ground truth (or an empty shard) contribute zeros to the additive sums
        vals = ctx.all_sum([pixel_sums.get(k, 0.0) for k in SUM_KEYS])
        metrics = finalize(dict(zip(SUM_KEYS, vals)))
        for k in ("epe", "d1", "d1_abs3", "bad1", "bad3"):
            out[k] = metrics[k]
    return out
