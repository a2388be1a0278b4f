"""DSMNet: dual-scale matching network (He et al., Remote Sensing 2021, 13(24):5050), signed ranges.

Pipeline (the authors' ``FullNet``):
  features (shared) → 1/4 (``high``) and 1/8 (``low``) maps of ``filters`` channels
  → difference volumes over the signed range at both scales
  → low: factorized 3D encoder-decoder → d_low (1/8)
  → high: volume + nearest ×2 (D, H, W) upsampling of the aggregated low volume → encoder-decoder → d_high (1/4)
  → refinement of d_high with the left image at 1/2 → d_refined; the prediction is d_refined resized
    bilinearly to full resolution (×2 in values), as their model outputs it.

The released ablations are settings of the same class: ``branches="high"`` / ``"low"`` (one scale, its
disparity refined directly), ``refine=False`` (the prediction is d_high resized ×4), and
``aggregation="plain"`` (seven full-resolution 3D convs instead of the encoder-decoder).

Range rule: candidates at 1/8 are ``dmin/8 … dmax/8 − 1`` and at 1/4 ``dmin/4 … dmax/4 − 1``, so the
nearest upsampling of the low volume along D lands each low candidate on the two high ones it covers;
the 1/8 encoder-decoder halves D twice, so the 1/8 candidate count must be a multiple of 4. Both hold
when dmin and dmax are multiples of 32 (``range_divisor``): ``disp_range`` is rounded outward to them
(``self.disp_range``; the request is ``self.requested_range``). ``(-64, 64)`` is the authors' US3D
``max_disp=64`` ([−8, 8) at 1/8, [−16, 16) at 1/4); ``(-192, 128)`` their GaoFen-7 setting. Inputs are
padded (replicate) to multiples of 32 and every output is cropped back.
"""
from __future__ import annotations

import torch
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError
from rsadapt.nn import check_in_chans, crop_to, pad_to_divisor, round_disp_range
from rsadapt.nn.keras import KerasGroup
from rsadapt.nn.tf_ops import add_upsampled_nearest, resize_bilinear
from rsadapt.nn.volumes import difference_volume

from . import CAPABILITIES
from .blocks import DisparityRegression, FactorizedAggregation, FeatureExtractor, PlainAggregation, Refinement

DIVISOR = CAPABILITIES.divisor
RANGE_DIVISOR = CAPABILITIES.range_divisor
SCALES = {"low": 8, "high": 4}
BRANCHES = {"both": ("high", "low"), "high": ("high",), "low": ("low",)}
AGGREGATIONS = {"factorized": FactorizedAggregation, "plain": PlainAggregation}
# Keras layer-group names of the authors' models (automatic names: the low scale's is created first).
_KERAS_FEATURES = {"both": "feature_extractor", "high": "high_scale_feature_extractor",
                   "low": "low_scale_feature_extractor"}
_KERAS_AGGREGATION = {"factorized": "factorized_cost_aggregation", "plain": "plain_aggregation"}


class DSMNet(nn.Module):
    def __init__(self, disp_range=(-64, 64), in_chans: int = 3, filters: int = 16, refine_filters: int = 16,
                 blocks: tuple[int, int, int] = (6, 4, 4), branches: str = "both", aggregation: str = "factorized",
                 refine: bool = True, bn_momentum: float = 0.01) -> None:
        super().__init__()
        if branches not in BRANCHES:
            raise RsadaptError(f"dsmnet: branches must be one of {', '.join(BRANCHES)}, got {branches!r}")
        if aggregation not in AGGREGATIONS:
            raise RsadaptError(f"dsmnet: aggregation must be one of {', '.join(AGGREGATIONS)}, got {aggregation!r}")
        if not refine and branches != "both":
            raise RsadaptError("dsmnet: refine=False is the authors' dual-scale ablation (branches='both')")
        if len(tuple(blocks)) != 3 or any(int(n) < 0 for n in blocks):
            raise RsadaptError(f"dsmnet: blocks must be three residual-block counts, got {blocks!r}")
        self.disp_range = round_disp_range(disp_range, RANGE_DIVISOR, "dsmnet: disp_range")
        self.requested_range = (disp_range[0], disp_range[1])
        self.in_chans = check_in_chans(in_chans, "dsmnet: in_chans")
        self.branches, self.aggregation, self.refines = branches, aggregation, bool(refine)
        scales = BRANCHES[branches]
        dmin, dmax = self.disp_range
        self.features = FeatureExtractor(in_chans, filters, scales, tuple(int(n) for n in blocks))
        agg = AGGREGATIONS[aggregation]
        # registration order = the Keras creation order (low before high), for keras_state_dict
        if "low" in scales:
            self.agg_low = agg(filters, filters)
            self.regress_low = DisparityRegression(filters, dmin // 8, dmax // 8)
        if "high" in scales:
            self.agg_high = agg(filters, filters)
            self.regress_high = DisparityRegression(filters, dmin // 4, dmax // 4)
        if self.refines:
            self.refine = Refinement(in_chans, refine_filters)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="leaky_relu", a=0.3)  # Keras: he_normal
            elif isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.momentum = float(bn_momentum)  # Keras' momentum 0.99 is 0.01 here

    def keras_layout(self) -> list[KerasGroup]:
        """Which Keras layer group of the authors' file holds each submodule (their automatic names)."""
        both = self.branches == "both"
        agg = _KERAS_AGGREGATION[self.aggregation]
        layout = [KerasGroup(_KERAS_FEATURES[self.branches], "features")]
        if hasattr(self, "agg_low"):
            layout += [KerasGroup(agg, "agg_low"), KerasGroup("disparity_computation", "regress_low")]
        if hasattr(self, "agg_high"):
            layout += [KerasGroup(f"{agg}_1" if both else agg, "agg_high"),
                       KerasGroup("disparity_computation_1" if both else "disparity_computation", "regress_high")]
        if self.refines:
            layout.append(KerasGroup("refinement", "refine"))
        return layout

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        b, _, h, w = left.shape
        left, right = pad_to_divisor(left, right, DIVISOR)
        feats = self.features(torch.cat([left, right], dim=0))  # Siamese: one pass over both views
        dmin, dmax = self.disp_range
        coarse: dict[int, torch.Tensor] = {}  # scale → disparity in that scale's pixels
        low_volume = None
        if "low" in feats:
            f = feats["low"]
            low_volume = self.agg_low(difference_volume(f[:b], f[b:], dmin // 8, dmax // 8))
            coarse[8] = self.regress_low(low_volume)
        if "high" in feats:
            f = feats["high"]
            volume = difference_volume(f[:b], f[b:], dmin // 4, dmax // 4)
            if low_volume is not None:
                volume = add_upsampled_nearest(volume, low_volume, 2)
            del low_volume
            coarse[4] = self.regress_high(self.agg_high(volume))
        multiscale = [ScalePrediction(crop_to(d * s, h, w, s), s, f"scale{s}") for s, d in
                      sorted(coarse.items(), reverse=True)]
        if self.refines:
            s = min(coarse)  # the finest estimate is refined (1/4, or 1/8 in the low-only ablation)
            refined = self.refine(coarse[s], left) * 2          # 1/2 map, full-resolution pixels
            multiscale.append(ScalePrediction(crop_to(refined, h, w, 2), 2, "refined"))
            final = refined
        else:
            final = coarse[4] * 4
        disparity = crop_to(resize_bilinear(final, (left.shape[-2], left.shape[-1])), h, w)
        return StereoOutput(disparity=disparity, multiscale=multiscale)


def full_resolution(output: StereoOutput, size: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Every multiscale output bilinearly resized to ``size``, as the authors' Keras model returns them
    (``tf.image.resize`` then × scale; the values here are already in full-resolution pixels). Exact
    for inputs whose H and W are multiples of 32 (no padding)."""
    return {p.name: resize_bilinear(p.disparity, tuple(size)) for p in output.multiscale}
