"""Unsupervised photometric loss (config key ``unsupervised``).

L = Σ_s w_s · (λ_p L_ap + λ_census L_census + λ_sm L_sm) over every output scale s, where

- L_ap = mean over non-occluded pixels of α(1 − SSIM)/2 + (1 − α)|I − Ĩ|, Ĩ(x) = R(x − d(x));
- a pixel is occluded when |d_l(x) − d_r(x − d_l(x))|² ≥ τ_s (τ = [5, 2, 1] coarse to fine, in pixels
  of that scale, so coarse scales are lenient); pixels sampled outside the frame or without data
  (black borders) are dropped too; the mask is detached;
- L_census: 7×7 soft census distance under the same mask (robust to radiometric differences);
- L_grad (``gradient``, off by default): L1 distance of the image gradients under the same mask, blind
  to a brightness offset between the views (on real US3D pairs it did not help: docs/accuracy.md);
- L_sm: edge-aware first-order smoothness of the disparity in pixels of that scale.

``vshifts`` (full-resolution rows, default ``[0]``): candidate vertical alignments of the other view.
Real epipolar satellite pairs keep a residual vertical offset (the shared US3D tiles: up to 2.5 px);
with several candidates the other view is moved by each offset (scaled to the output's resolution) and
the photometric error λ_p L_ap + λ_census L_census + λ_grad L_grad of each pixel is the minimum over
them. Measured on a real crop (tests/test_losses.py): a pair misregistered by 2 rows goes from 1.97 px
EPE (one alignment) to 0.24 with candidates −2…2, but on a registered pair the extra freedom finds
spurious matches (0.17 → 0.88 px): oriented texture (roads, roof edges) lets a row shift stand in for
a disparity. Choosing one offset per sample instead (lowest mean error) was worse still (1.19 px on the
registered pair: the same ambiguity, for the whole image), so it is not offered.

The right-view prediction (``model.predict_right``, mirror trick) gets the same loss in its own view
(``symmetric``, on by default): it is needed for the occlusion mask, and without its own photometric
term it would never learn. Photometric terms run on both views divided by their joint per-sample
maximum (:func:`unit_scale`), comparable for 8- to 16-bit data. Options: ``weights`` (per scale),
``photometric`` 1.0, ``census`` 1.0, ``smoothness`` 0.1, ``alpha`` 0.85, ``occlusion_tau`` [5, 2, 1],
``census_patch`` 7, ``gradient`` 0.0, ``vshifts`` [0], ``smooth_gamma`` 1.0, ``symmetric`` True.
"""
from __future__ import annotations

import torch

from ..errors import RsadaptError
from ..types import ScalePrediction
from .base import LossResult, masked_mean, merge_config, model_arch, scale_weights
from .consistency import image_data_mask
from .photometric import (appearance, census_distance, edge_aware_smoothness, gradient_distance, resize_image,
                          shift_rows, unit_scale)
from .warping import occlusion_mask, warp_left_to_right, warp_right_to_left

CONFIG_KEY = "unsupervised"
DEFAULTS = {"weights": None, "photometric": 1.0, "census": 1.0, "smoothness": 0.1, "alpha": 0.85,
            "occlusion_tau": [5.0, 2.0, 1.0], "census_patch": 7, "gradient": 0.0, "vshifts": [0.0],
            "smooth_gamma": 1.0, "symmetric": True}


def taus_for(preds: list[ScalePrediction], taus: list[float]) -> list[float]:
    """One τ per prediction: one each when the counts match, else by rank of the output resolution
    (the finest resolution gets the last τ, coarser ones the earlier, the coarsest beyond get τ[0])."""
    if len(preds) == len(taus):
        return list(taus)
    widths = sorted({p.disparity.shape[-1] for p in preds}, reverse=True)  # fine → coarse
    by_width = {w: taus[max(len(taus) - 1 - rank, 0)] for rank, w in enumerate(widths)}
    return [by_width[p.disparity.shape[-1]] for p in preds]


def photometric_error(image, recon, cfg) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel (weighted sum, L_ap, L_census, L_grad) of one reconstruction."""
    ap = appearance(image, recon, cfg["alpha"])
    census = census_distance(image, recon, cfg["census_patch"]) if cfg["census"] else ap * 0
    grad = gradient_distance(image, recon) if cfg["gradient"] else ap * 0
    return cfg["photometric"] * ap + cfg["census"] * census + cfg["gradient"] * grad, ap, census, grad


def view_terms(image, other, disp, disp_other, data_mask, tau, cfg, *, right_view: bool, rows_per_px: float = 1.0):
    """(photometric sum, L_ap, L_census, L_grad, L_sm, visible fraction) of one view at one scale;
    disparities in local px; the photometric terms are the per-pixel minimum over ``cfg['vshifts']``."""
    if right_view:
        occluded = occlusion_mask(torch.flip(disp, [-1]), torch.flip(disp_other, [-1]), tau).flip(-1)
    else:
        occluded = occlusion_mask(disp, disp_other, tau)
    best, inside_any = None, None
    for shift in cfg["vshifts"]:  # the other view moved by the candidate offset (opposite for the right view)
        moved = shift_rows(other, (-shift if right_view else shift) * rows_per_px)
        recon, inside = (warp_left_to_right if right_view else warp_right_to_left)(moved, disp)
        terms = torch.cat(photometric_error(image, recon, cfg), dim=1)  # B×4×H×W
        if best is None:
            best, inside_any = terms, inside
        else:
            best = torch.where(terms[:, :1] < best[:, :1], terms, best)
            inside_any = inside_any & inside
    mask = (inside_any & ~occluded & data_mask).detach()
    total, ap, census, grad = (masked_mean(best[:, i:i + 1], mask) for i in range(4))
    smooth = edge_aware_smoothness(disp, image, cfg["smooth_gamma"]).mean()
    return total, ap, census, grad, smooth, float(mask.float().mean())


class UnsupervisedLoss:
    def __init__(self, arch: str | None = None, **cfg) -> None:
        self.cfg = merge_config(CONFIG_KEY, DEFAULTS, cfg)
        self.arch = arch
        if not self.cfg["occlusion_tau"]:
            raise RsadaptError("loss 'unsupervised': occlusion_tau must list at least one threshold")
        shifts = self.cfg["vshifts"]
        if (not isinstance(shifts, (list, tuple)) or not shifts
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= 16 for v in shifts)):
            raise RsadaptError(f"loss 'unsupervised': vshifts must list 1+ row offsets within ±16 px, got {shifts!r}")
        for key in ("photometric", "census", "gradient", "smoothness"):
            value = self.cfg[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise RsadaptError(f"loss 'unsupervised': {key} must be a number ≥ 0, got {value!r}")

    def __call__(self, model, batch: dict) -> LossResult:
        left_raw, right_raw = batch["left"], batch["right"]
        out_left = model(left_raw, right_raw)
        out_right = model.predict_right(left_raw, right_raw)
        preds_l, preds_r = out_left.predictions(), out_right.predictions()
        if len(preds_l) != len(preds_r):
            raise RsadaptError("loss 'unsupervised': left and right forward passes gave different output lists")
        weights = scale_weights(preds_l, self.cfg["weights"], self.arch or model_arch(model), CONFIG_KEY)
        taus = taus_for(preds_l, [float(t) for t in self.cfg["occlusion_tau"]])
        left01, right01 = unit_scale(left_raw.float(), right_raw.float())
        data_l, data_r = image_data_mask(left_raw), image_data_mask(right_raw)
        full_w = left_raw.shape[-1]
        cfg = self.cfg
        total = out_left.disparity.new_zeros(())
        sums = {"ap": 0.0, "census": 0.0, "grad": 0.0, "smooth": 0.0, "visible": 0.0}
        for p_l, p_r, weight, tau in zip(preds_l, preds_r, weights, taus):
            size = tuple(p_l.disparity.shape[-2:])
            factor = full_w / size[1]
            d_l, d_r = p_l.disparity / factor, p_r.disparity / factor
            img_l, img_r = resize_image(left01, size), resize_image(right01, size)
            mask_l = resize_image(data_l.float(), size) > 0.5
            mask_r = resize_image(data_r.float(), size) > 0.5
            rows = size[0] / left_raw.shape[-2]
            views = [view_terms(img_l, img_r, d_l, d_r, mask_l, tau, cfg, right_view=False, rows_per_px=rows)]
            if cfg["symmetric"]:
                views.append(view_terms(img_r, img_l, d_r, d_l, mask_r, tau, cfg, right_view=True, rows_per_px=rows))
            for photo, ap, census, grad, smooth, visible in views:
                scale_loss = photo + cfg["smoothness"] * smooth
                total = total + weight * scale_loss / len(views)
                for key, value in (("ap", ap), ("census", census), ("grad", grad), ("smooth", smooth)):
                    sums[key] += float(value.detach()) / len(views) / len(preds_l)
                sums["visible"] += visible / len(views) / len(preds_l)
        terms = {**sums, "total": float(total.detach())}
        return LossResult(total, terms, out_left)
