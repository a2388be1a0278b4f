"""HMSMNet: hierarchical multi-scale matching network (He et al., ISPRS J. 2022), signed ranges.

Pipeline (hourglass mapping, five in all):
  features (shared) → concat volumes at 1/4, 1/8, 1/16 over the signed range
  → hourglass ``hg4``, ``hg8``, ``hg16`` (one per scale)
  → d16 from hg16 · fuse(hg16 → 1/8) → hourglass ``hg8_fused`` → d8
  · fuse(hg8_fused → 1/4) → hourglass ``hg4_fused`` → d4 → refinement at full resolution.

Range rule: candidates must align across the three scales (the fusion upsamples the coarse volume ×2
along D), so ``disp_range`` is rounded outward to multiples of 16 full-resolution pixels (one candidate
at 1/16); the rounded range is ``self.disp_range``, the requested one ``self.requested_range``.
Inputs of any H×W are padded (replicate) to multiples of 16 and every output is cropped back.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError

from .blocks import (AttentionFusion, DisparityRegression, FeatureExtractor, Hourglass3d, Refinement,
                     adapt_input_conv, concat_cost_volume)

DIVISOR = 16
RANGE_DIVISOR = 16
SCALES = (16, 8, 4)
FAITHFUL_DILATIONS = (1, 1, 1, 1, 2, 2, 4, 4, 1, 1)
# First convs whose input channels depend on in_chans, with the per-band groups of their input
# (the refinement sees [disparity | left bands | gx bands | gy bands]).
_BAND_CONVS = {"features.conv1.0.weight": (0, 1), "refine.convs.0.0.weight": (1, 3)}


def round_range(disp_range, multiple: int = RANGE_DIVISOR) -> tuple[int, int]:
    """Validate ``(dmin, dmax)`` and round it outward to multiples of ``multiple``."""
    try:
        dmin, dmax = (float(v) for v in disp_range)
    except (TypeError, ValueError):
        raise RsadaptError(f"hmsmnet: disp_range must be (dmin, dmax), got {disp_range!r}") from None
    if not (math.isfinite(dmin) and math.isfinite(dmax)) or dmin >= dmax:
        raise RsadaptError(f"hmsmnet: disp_range must have finite dmin < dmax (half-open), got {disp_range!r}")
    return multiple * math.floor(dmin / multiple), multiple * math.ceil(dmax / multiple)


class HMSMNet(nn.Module):
    def __init__(self, disp_range=(-64, 64), in_chans: int = 3, width: int = 16, hourglass_width: int = 16,
                 refine_width: int = 32, dilations: tuple[int, ...] = FAITHFUL_DILATIONS) -> None:
        super().__init__()
        if not isinstance(in_chans, int) or in_chans < 1:
            raise RsadaptError(f"hmsmnet: in_chans must be a positive integer, got {in_chans!r}")
        self.disp_range = round_range(disp_range)
        self.requested_range = (disp_range[0], disp_range[1])
        self.in_chans = in_chans
        dmin, dmax = self.disp_range
        self.features = FeatureExtractor(in_chans, width, tuple(dilations))
        volume_ch = 2 * width
        self.hg4 = Hourglass3d(volume_ch, hourglass_width)
        self.hg8 = Hourglass3d(volume_ch, hourglass_width)
        self.hg16 = Hourglass3d(volume_ch, hourglass_width)
        self.fuse8 = AttentionFusion(hourglass_width)
        self.hg8_fused = Hourglass3d(hourglass_width, hourglass_width)
        self.fuse4 = AttentionFusion(hourglass_width)
        self.hg4_fused = Hourglass3d(hourglass_width, hourglass_width)
        self.regress = nn.ModuleDict({f"s{s}": DisparityRegression(hourglass_width, dmin // s, dmax // s, s)
                                      for s in SCALES})
        self.refine = Refinement(in_chans, refine_width)
        self._register_load_state_dict_pre_hook(self._adapt_band_count)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="leaky_relu", a=0.2)

    def _adapt_band_count(self, state_dict, prefix, *args, **kwargs) -> None:
        """Weights saved for another band count load by adapting the band-dependent first convs."""
        for key, (lead, groups) in _BAND_CONVS.items():
            name = prefix + key
            weight = state_dict.get(name)
            if weight is None or weight.ndim != 4:
                continue
            src = (weight.shape[1] - lead) / groups
            if src == self.in_chans or not src.is_integer():
                continue
            src = int(src)
            parts = [weight[:, :lead]] if lead else []
            parts += [adapt_input_conv(weight[:, lead + g * src: lead + (g + 1) * src], self.in_chans)
                      for g in range(groups)]
            state_dict[name] = torch.cat(parts, dim=1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        if left.ndim != 4 or left.shape != right.shape:
            raise RsadaptError(f"hmsmnet: left and right must be B×C×H×W of one shape, got "
                               f"{tuple(left.shape)} and {tuple(right.shape)}")
        if left.shape[1] != self.in_chans:
            raise RsadaptError(f"hmsmnet: built for in_chans={self.in_chans}, got {left.shape[1]} bands")
        b, _, h, w = left.shape
        ph, pw = (-h) % DIVISOR, (-w) % DIVISOR
        if ph or pw:
            left = F.pad(left, (0, pw, 0, ph), mode="replicate")
            right = F.pad(right, (0, pw, 0, ph), mode="replicate")
        # One pass over both views: the features are shared (Siamese).
        feats = self.features(torch.cat([left, right], dim=0))
        dmin, dmax = self.disp_range
        vols = {s: concat_cost_volume(f[:b], f[b:], dmin // s, dmax // s) for s, f in zip((4, 8, 16), feats)}
        agg4, agg8, agg16 = self.hg4(vols[4]), self.hg8(vols[8]), self.hg16(vols[16])
        del vols
        agg8 = self.hg8_fused(self.fuse8(agg16, agg8))
        agg4 = self.hg4_fused(self.fuse4(agg8, agg4))
        coarse = {16: self.regress["s16"](agg16), 8: self.regress["s8"](agg8), 4: self.regress["s4"](agg4)}
        final = self.refine(coarse[4], left)[:, :, :h, :w]
        multiscale = [ScalePrediction(coarse[s][:, :, :math.ceil(h / s), :math.ceil(w / s)], s, f"scale{s}")
                      for s in SCALES]
        multiscale.append(ScalePrediction(final, 1, "refined"))
        return StereoOutput(disparity=final, multiscale=multiscale)


# --- factories ------------------------------------------------------------------------------------
def _build(disp_range, in_chans, defaults: dict, kwargs: dict) -> HMSMNet:
    cfg = {**defaults, **kwargs}
    unknown = set(cfg) - {"width", "hourglass_width", "refine_width", "dilations"}
    if unknown:
        raise RsadaptError(f"hmsmnet: unknown argument(s) {', '.join(sorted(unknown))}")
    return HMSMNet(disp_range=disp_range, in_chans=in_chans, **cfg)


def hmsmnet(disp_range=(-64, 64), in_chans: int = 3, **kwargs) -> HMSMNet:
    """Faithful HMSMNet (≈1.31 M parameters for RGB)."""
    return _build(disp_range, in_chans, {}, kwargs)


def hmsmnet_lite(disp_range=(-64, 64), in_chans: int = 3, **kwargs) -> HMSMNet:
    """Half the channels everywhere (≈¼ of the parameters and of the 3D work), same depth."""
    return _build(disp_range, in_chans, {"width": 8, "hourglass_width": 8, "refine_width": 16}, kwargs)


def hmsmnet_tiny(disp_range=(-64, 64), in_chans: int = 3, **kwargs) -> HMSMNet:
    """For tests: 4 channels (8 in the refinement); the same structure as the others."""
    return _build(disp_range, in_chans, {"width": 4, "hourglass_width": 4, "refine_width": 8}, kwargs)
