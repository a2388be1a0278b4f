"""Unsupervised loss for parallax-attention networks (config key ``unsupervised_attention``).

L = λ_p L_ap(final) + λ_sm L_sm(final) + Σ_s w_s (L_pam_photo + λ_ps L_pam_smooth + λ_pc L_pam_cycle)

on the ``extras`` a PASMNet-like network returns in train mode (see plugins/rsadapt_pasmnet/model.py):
``att`` [(att_left_to_right, att_right_to_left)] B×h×w×w per stage, ``att_cycle`` [(cycle_left,
cycle_right)], ``valid_mask`` [(valid_left, valid_right)] B×1×h×w, ``padded_size`` (H_pad, W_pad).

- final: appearance (α-SSIM/L1) of the right image warped by the final disparity, over in-frame pixels
  that the finest stage marks valid, plus edge-aware smoothness (λ_sm = 0.1);
- PAM photometric: each view rebuilt from the other through its attention rows
  (left_rec[y, x] = Σ_x' att_left_to_right[y, x, x'] · right[y, x']), L1, masked by validity;
- PAM smoothness: |M(y, x, x') − M(y+1, x, x')| + |M(y, x, x') − M(y+1, x+1, x'+1)| for both maps;
- PAM cycle: |cycle − I| on valid pixels' rows, both views.
Stage weights default to [0.2, 0.3, 0.5] (coarse → fine); λ_ps = λ_pc = 5 weigh the PAM regularisers
as the PASMnet authors' training does. Images are the [0, 1]-scaled views padded like the network's
inputs (replicate, bottom/right) then area-resized to each stage.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import RsadaptError
from .base import LossResult, masked_mean, merge_config
from .consistency import image_data_mask
from .photometric import appearance, edge_aware_smoothness, resize_image, unit_scale
from .warping import warp_right_to_left

CONFIG_KEY = "unsupervised_attention"
DEFAULTS = {"stage_weights": [0.2, 0.3, 0.5], "photometric": 1.0, "smoothness": 0.1, "alpha": 0.85,
            "pam_smoothness": 5.0, "pam_cycle": 5.0, "smooth_gamma": 1.0}


def rebuild_through_attention(att: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """out[b, c, y, x] = Σ_x' att[b, y, x, x'] · source[b, c, y, x']."""
    return torch.einsum("byxk,bcyk->bcyx", att, source)


def pam_photometric(att_lr, att_rl, left, right, valid_left, valid_right) -> torch.Tensor:
    left_rec = rebuild_through_attention(att_lr, right)
    right_rec = rebuild_through_attention(att_rl, left)
    err_l = (left - left_rec).abs().mean(dim=1, keepdim=True)
    err_r = (right - right_rec).abs().mean(dim=1, keepdim=True)
    return masked_mean(err_l, valid_left > 0.5) + masked_mean(err_r, valid_right > 0.5)


def pam_smoothness(att: torch.Tensor) -> torch.Tensor:
    vertical = (att[:, :-1] - att[:, 1:]).abs().mean()
    diagonal = (att[:, :-1, :-1, :-1] - att[:, 1:, 1:, 1:]).abs().mean()
    return vertical + diagonal


def pam_cycle(cycle: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(cycle.shape[-1], device=cycle.device, dtype=cycle.dtype)
    err = (cycle - eye).abs()  # B×h×w×w
    rows = (valid[:, 0] > 0.5).unsqueeze(-1).expand_as(err)
    return masked_mean(err, rows)


def _stage_images(image01: torch.Tensor, padded: tuple[int, int], size: tuple[int, int]) -> torch.Tensor:
    h, w = image01.shape[-2:]
    pad = (0, padded[1] - w, 0, padded[0] - h)
    if any(pad):
        image01 = F.pad(image01, pad, mode="replicate")
    return resize_image(image01, size)


class AttentionUnsupervisedLoss:
    def __init__(self, arch: str | None = None, **cfg) -> None:
        self.cfg = merge_config(CONFIG_KEY, DEFAULTS, cfg)
        self.arch = arch

    def __call__(self, model, batch: dict) -> LossResult:
        left_raw, right_raw = batch["left"], batch["right"]
        out = model(left_raw, right_raw)
        extras = out.extras
        for key in ("att", "att_cycle", "valid_mask"):
            if key not in extras:
                raise RsadaptError(f"loss {CONFIG_KEY!r}: the network's output has no extras[{key!r}] "
                                   f"(needs a parallax-attention network in train mode, e.g. pasmnet)")
        atts, cycles, valids = extras["att"], extras["att_cycle"], extras["valid_mask"]
        weights = [float(w) for w in self.cfg["stage_weights"]]
        if len(weights) != len(atts):
            raise RsadaptError(f"loss {CONFIG_KEY!r}: {len(weights)} stage_weights for {len(atts)} attention stages")
        cfg = self.cfg
        left01, right01 = unit_scale(left_raw.float(), right_raw.float())
        h, w = left_raw.shape[-2:]
        padded = tuple(extras.get("padded_size", (h, w)))

        # final disparity: photometric on pixels valid at the finest stage, in frame and with data
        disp = out.disparity
        recon, inside = warp_right_to_left(right01, disp)
        valid_fine = F.interpolate(valids[-1][0].float(), size=padded, mode="nearest")[..., :h, :w] > 0.5
        mask = (inside & valid_fine & image_data_mask(left_raw)).detach()
        photo = masked_mean(appearance(left01, recon, cfg["alpha"]), mask)
        smooth = edge_aware_smoothness(disp, left01, cfg["smooth_gamma"]).mean()
        total = cfg["photometric"] * photo + cfg["smoothness"] * smooth
        terms = {"photo": float(photo.detach()), "smooth": float(smooth.detach())}
        sums = {"pam_photo": 0.0, "pam_smooth": 0.0, "pam_cycle": 0.0}
        for weight, (att_lr, att_rl), (cyc_l, cyc_r), (val_l, val_r) in zip(weights, atts, cycles, valids):
            size = tuple(att_lr.shape[1:3])
            img_l, img_r = _stage_images(left01, padded, size), _stage_images(right01, padded, size)
            p = pam_photometric(att_lr, att_rl, img_l, img_r, val_l, val_r)
            s = pam_smoothness(att_lr) + pam_smoothness(att_rl)
            c = pam_cycle(cyc_l, val_l) + pam_cycle(cyc_r, val_r)
            total = total + weight * (p + cfg["pam_smoothness"] * s + cfg["pam_cycle"] * c)
            for key, value in (("pam_photo", p), ("pam_smooth", s), ("pam_cycle", c)):
                sums[key] += weight * float(value.detach())
        terms.update(sums)
        terms["total"] = float(total.detach())
        return LossResult(total, terms, out)
