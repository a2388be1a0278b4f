"""HMSMNet: hierarchical multi-scale matching network (He et al., ISPRS J. 2022), signed ranges.

Pipeline (hourglass mapping, five in all):
  features (shared) → concat volumes at 1/4, 1/8, 1/16 over the signed range
  → hourglass ``hg4``, ``hg8``, ``hg16`` (one per scale)
  → d16 from hg16 · fuse(hg16 → 1/8) → hourglass ``hg8_fused`` → d8
  · fuse(hg8_fused → 1/4) → hourglass ``hg4_fused`` → d4 → refinement at full resolution.

Range rule: candidates must align across the three scales (the fusion upsamples the coarse volume ×2
along D), so ``disp_range`` is rounded outward to multiples of 16 full-resolution pixels (one candidate
at 1/16); the rounded range is ``self.disp_range``, the requested one ``self.requested_range``.
Inputs of any H×W are padded (replicate) to multiples of 16 and every output is cropped back. The
variants (``hmsmnet``, ``hmsmnet_lite``, ``hmsmnet_tiny``) are settings of :class:`HMSMNet` registered in
the package's ``__init__``; weights saved for another band count are refitted by rsadapt on load (the
band convs are declared in ``CAPABILITIES.first_conv``), and rsadapt checks the input pair before
``forward`` runs.
"""
from __future__ import annotations


import torch
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.nn import crop_to, pad_to_divisor, round_disp_range

from . import CAPABILITIES
from .blocks import AttentionFusion, DisparityRegression, FeatureExtractor, Hourglass3d, Refinement, concat_cost_volume

DIVISOR = CAPABILITIES.divisor
RANGE_DIVISOR = CAPABILITIES.range_divisor
SCALES = (16, 8, 4)
FAITHFUL_DILATIONS = (1, 1, 1, 1, 2, 2, 4, 4, 1, 1)
class HMSMNet(nn.Module):
    def __init__(self, disp_range=(-64, 64), in_chans: int = 3, width: int = 16, hourglass_width: int = 16,
                 refine_width: int = 32, dilations: tuple[int, ...] = FAITHFUL_DILATIONS) -> None:
        super().__init__()
        self.disp_range = round_disp_range(disp_range, RANGE_DIVISOR, "hmsmnet: disp_range")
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
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="leaky_relu", a=0.2)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        b, _, h, w = left.shape
        left, right = pad_to_divisor(left, right, DIVISOR)
        # One pass over both views: the features are shared (Siamese).
        feats = self.features(torch.cat([left, right], dim=0))
        dmin, dmax = self.disp_range
        vols = {s: concat_cost_volume(f[:b], f[b:], dmin // s, dmax // s) for s, f in zip((4, 8, 16), feats)}
        agg4, agg8, agg16 = self.hg4(vols[4]), self.hg8(vols[8]), self.hg16(vols[16])
        del vols
        agg8 = self.hg8_fused(self.fuse8(agg16, agg8))
        agg4 = self.hg4_fused(self.fuse4(agg8, agg4))
        coarse = {16: self.regress["s16"](agg16), 8: self.regress["s8"](agg8), 4: self.regress["s4"](agg4)}
        final = crop_to(self.refine(coarse[4], left), h, w)
        multiscale = [ScalePrediction(crop_to(coarse[s], h, w, s), s, f"scale{s}") for s in SCALES]
        multiscale.append(ScalePrediction(final, 1, "refined"))
        return StereoOutput(disparity=final, multiscale=multiscale)
