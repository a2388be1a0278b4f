"""Supervised multi-scale smooth-L1 (config key ``supervised``).

Each prediction is compared with the ground truth resampled to its resolution; values are NOT rescaled
(``ScalePrediction`` values are full-resolution pixels). Pixels count when the ground truth is valid
(finite, ``batch["valid"]``) and inside the model's range [dmin, dmax). Scale weights, coarse to
fine, default to the architecture's registered ``loss_weights`` (CFNet stages, HMSMNet
[0.5, 0.7, 1.0, 0.6]…). Options:

- ``weights``: list overriding the per-scale weights (None: from the registry);
- ``gt_resample``: ``"nearest"`` (pick a ground-truth sample, never invent a value between a roof
  and the street) or ``"mean"`` (masked average pooling over valid pixels, valid when ≥ half are);
- ``beta``: smooth-L1 transition (px).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import RsadaptError
from .base import LossResult, masked_mean, merge_config, model_arch, scale_weights

CONFIG_KEY = "supervised"
DEFAULTS = {"weights": None, "gt_resample": "nearest", "beta": 1.0}


def resample_ground_truth(gt: torch.Tensor, valid: torch.Tensor, size: tuple[int, int], method: str):
    """Ground truth (NaN where invalid) and its validity at ``size``."""
    if tuple(gt.shape[-2:]) == tuple(size):
        return gt, valid
    if method == "nearest":
        out = F.interpolate(gt, size=size, mode="nearest")
        ok = F.interpolate(valid.float(), size=size, mode="nearest") > 0.5
        return out, ok & torch.isfinite(out)
    if method == "mean":
        weight = valid.float()
        total = F.interpolate(torch.where(valid, gt, torch.zeros_like(gt)), size=size, mode="area")
        frac = F.interpolate(weight, size=size, mode="area")
        out = total / frac.clamp_min(1e-6)
        return out, frac >= 0.5
    raise RsadaptError(f"loss 'supervised': gt_resample {method!r} not one of nearest, mean")


class SupervisedLoss:
    def __init__(self, arch: str | None = None, **cfg) -> None:
        self.cfg = merge_config(CONFIG_KEY, DEFAULTS, cfg)
        self.arch = arch
        if self.cfg["gt_resample"] not in ("nearest", "mean"):
            raise RsadaptError(f"loss 'supervised': gt_resample {self.cfg['gt_resample']!r} not one of nearest, mean")

    def __call__(self, model, batch: dict) -> LossResult:
        if batch.get("disp") is None:
            raise RsadaptError("loss 'supervised': the batch has no 'disp' ground truth")
        out = model(batch["left"], batch["right"])
        gt = batch["disp"].to(out.disparity)
        valid = torch.isfinite(gt)
        if batch.get("valid") is not None:
            valid &= batch["valid"].to(torch.bool)
        dmin, dmax = model.disp_range
        valid &= (gt.nan_to_num(dmin - 1.0) >= dmin) & (gt.nan_to_num(dmax) < dmax)
        preds = out.predictions()
        weights = scale_weights(preds, self.cfg["weights"], self.arch or model_arch(model), CONFIG_KEY)
        total = out.disparity.new_zeros(())
        terms: dict[str, float] = {}
        for index, (pred, weight) in enumerate(zip(preds, weights)):
            gt_s, valid_s = resample_ground_truth(gt, valid, tuple(pred.disparity.shape[-2:]), self.cfg["gt_resample"])
            err = F.smooth_l1_loss(pred.disparity, gt_s.nan_to_num(0.0), beta=self.cfg["beta"], reduction="none")
            term = masked_mean(err, valid_s)
            total = total + weight * term
            terms[f"sl1.{pred.name or index}"] = float(term.detach())
        terms["valid_frac"] = float(valid.float().mean())
        terms["total"] = float(total.detach())
        return LossResult(total, terms, out)
