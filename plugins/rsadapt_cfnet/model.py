"""CFNet (Shen et al., CVPR 2021, "Cascade and Fused Cost Volume for Robust Stereo Matching") over
signed disparity ranges.

Fused stage: group-wise + concat volumes at 1/8, 1/16, 1/32 on a fixed candidate grid, merged by an
encoder-decoder (``combine1``) and a hourglass (``dres3``). Cascade: at 1/4 then 1/2 the search range
is the previous prediction d̂ ± ((s + 1)·σ + ε) with learnable s (``gamma_s*``) and ε (``beta_s*``),
sampled per pixel and scored by two hourglasses each.

Ranges: ``disp_range=(dmin, dmax)`` (full-resolution px, half-open) may be negative. The fused grid
needs whole candidates at 1/32, so it covers ``disp_range`` rounded outward to multiples of 32
(``self.fused_range``). Each cascade stage clamps its search range as the authors do (see
``stage_clamp``): at ``dmin`` below, loosely above, so a prediction near the top of the range may
exceed ``dmax`` a little, as theirs may exceed ``maxdisp`` (``range_clamp="range"`` keeps it inside). ``disp_range=(0, D)`` with D a multiple of
32 is the authors' ``maxdisp=D`` exactly (their first eval output is ``disparity``).

Training outputs (``multiscale``, nine, in the order of ``LOSS_WEIGHTS``) are all at full resolution,
as the authors compute their loss: the fused stage's two auxiliary costs are upsampled trilinearly
(disparity axis included) before their softmax; every other output is regressed at its stage and
upsampled bilinearly. (The authors scale their second cascade's middle output by 4 instead of 2 before
upsampling — a slip in a training-only output; here every output is in full-resolution px.)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError
from rsadapt.nn import check_disp_range, crop_to, pad_to_divisor

from . import CAPABILITIES, LOSS_WEIGHTS  # noqa: F401  (LOSS_WEIGHTS: the order of OUTPUT_NAMES)
from . import cost
from .blocks import FeatureExtraction, Hourglass, HourglassUp, classifier, residual, residual_pair

DIVISOR = CAPABILITIES.divisor  # five stride-2 levels in the feature net
RANGE_DIVISOR = CAPABILITIES.range_divisor  # the 1/32 volume needs whole candidates
OUTPUT_NAMES = tuple(f"{stage}.{out}" for stage in ("fused", "cascade4", "cascade2") for out in ("pre", "hg1", "hg2"))


@dataclass(frozen=True)
class CFNetConfig:
    """Widths of every part; the defaults are the published network."""

    stem: int = 32
    blocks: tuple[int, ...] = (64, 128, 192, 256, 512)  # 1/2 … 1/32
    groups: int = 40  # group-wise correlation groups (the 1/2 stage uses half)
    gw_per_group: tuple[int, ...] = (4, 4, 4, 8, 8)  # gw channels = groups_at_level × this
    concat: tuple[int, ...] = (6, 12, 12, 12, 12)
    concat_mid: tuple[int, ...] = (32, 128, 128, 128, 128)
    fused_ch: int = 32
    cascade4_ch: int = 32
    cascade2_ch: int = 16
    samples4: int = 14  # inner samples at 1/4 (+ both range ends)
    samples2: int = 10  # inner samples at 1/2 (+ both range ends)

    def scaled(self, width: float) -> CFNetConfig:
        """Same structure, every width × ``width`` (groups kept even so the 1/2 stage can halve them)."""
        if not (isinstance(width, (int, float)) and 0 < width <= 4):
            raise RsadaptError(f"cfnet: width must be in (0, 4], got {width!r}")

        def ch(c: int) -> int:
            return max(1, int(round(c * width)))

        return replace(self, stem=ch(self.stem), blocks=tuple(ch(c) for c in self.blocks),
                       groups=max(2, 2 * int(round(self.groups / 2 * width))),
                       concat=tuple(ch(c) for c in self.concat), concat_mid=tuple(ch(c) for c in self.concat_mid),
                       fused_ch=ch(self.fused_ch), cascade4_ch=ch(self.cascade4_ch), cascade2_ch=ch(self.cascade2_ch))

    @property
    def gw(self) -> tuple[int, ...]:
        groups = (self.groups // 2,) + (self.groups,) * 4
        return tuple(g * m for g, m in zip(groups, self.gw_per_group))

    def validate(self) -> None:
        for name in ("samples4", "samples2"):
            n = getattr(self, name)
            if not isinstance(n, int) or n < 2 or (n + 2) % 4:
                raise RsadaptError(f"cfnet: {name}={n!r}: samples + 2 must be a positive multiple of 4 (hourglass)")
        if self.groups < 2 or self.groups % 2:
            raise RsadaptError(f"cfnet: groups={self.groups!r} must be even and ≥ 2")


def fused_grid(disp_range: tuple[int, int]) -> tuple[int, int]:
    """``disp_range`` rounded outward to multiples of RANGE_DIVISOR."""
    dmin, dmax = disp_range
    return (math.floor(dmin / RANGE_DIVISOR) * RANGE_DIVISOR, math.ceil(dmax / RANGE_DIVISOR) * RANGE_DIVISOR)


RANGE_CLAMPS = ("authors", "range")


def stage_clamp(disp_range: tuple[int, int], scale: int, mode: str = "authors") -> tuple[float, float]:
    """Bounds (stage px) of a cascade stage's search range at 1/``scale``.

    ``"authors"``: they clamp to ``[0, maxdisp]`` at every stage in that stage's own pixels — the low
    end is the range's, the high end loose (the range's full-resolution width above the low end);
    shifted to ``dmin`` here, so ``(0, D)`` clamps exactly as their ``maxdisp=D``. ``"range"``: both ends
    at the requested half-open range, ``[dmin / scale, dmax / scale − 1]``, so predictions stay inside it
    (narrower searches; converges faster on small signed ranges)."""
    dmin, dmax = disp_range
    if mode == "range":
        return dmin / scale, dmax / scale - 1
    return dmin / scale, dmin / scale + (dmax - dmin)


class CFNet(nn.Module):
    def __init__(self, disp_range=(0, 256), in_chans: int = 3, config: CFNetConfig | None = None,
                 differentiable_range: bool = False, range_clamp: str = "authors") -> None:
        super().__init__()
        config = config or CFNetConfig()
        config.validate()
        self.disp_range = check_disp_range(disp_range, "cfnet: disp_range")
        self.fused_range = fused_grid(self.disp_range)
        self.in_chans = in_chans
        self.config = config
        self.differentiable_range = bool(differentiable_range)
        if range_clamp not in RANGE_CLAMPS:
            raise RsadaptError(f"cfnet: range_clamp={range_clamp!r} not one of {', '.join(RANGE_CLAMPS)}")
        self.range_clamp = range_clamp
        # The original casts cascade samples to integers, so s and ε receive no gradient there.
        self.nondifferentiable_parameters = () if self.differentiable_range else (
            "gamma_s3", "beta_s3", "gamma_s2", "beta_s2")
        c = config
        # declared first: the authors' state_dict lists them first
        self.gamma_s3 = nn.Parameter(torch.zeros(1))
        self.beta_s3 = nn.Parameter(torch.zeros(1))
        self.gamma_s2 = nn.Parameter(torch.zeros(1))
        self.beta_s2 = nn.Parameter(torch.zeros(1))
        self.feature_extraction = FeatureExtraction(in_chans, c.stem, c.blocks, c.gw, c.concat, c.concat_mid)
        vol8, vol16, vol32 = (c.groups + 2 * c.concat[i] for i in (2, 3, 4))
        self.dres0, self.dres1 = residual_pair(vol8, c.fused_ch)
        self.dres0_5, self.dres1_5 = residual_pair(vol16, 2 * c.fused_ch)
        self.dres0_6, self.dres1_6 = residual_pair(vol32, 2 * c.fused_ch)
        self.combine1 = HourglassUp(c.fused_ch)
        self.dres3 = Hourglass(c.fused_ch)
        for tag, ch, vol in (("s3", c.cascade4_ch, c.groups + 2 * c.concat[1] + 1),
                             ("s2", c.cascade2_ch, c.groups // 2 + 2 * c.concat[0] + 1)):
            first, second = residual_pair(vol, ch)
            setattr(self, f"confidence0_{tag}", first)
            setattr(self, f"confidence1_{tag}", second)
            setattr(self, f"confidence2_{tag}", Hourglass(ch))
            setattr(self, f"confidence3_{tag}", Hourglass(ch))
        for tag, ch in (("s3", c.cascade4_ch), ("s2", c.cascade2_ch)):
            for head in ("classif0", "classif1", "classifmid"):
                setattr(self, f"confidence_{head}_{tag}", classifier(ch))
        self.classif0, self.classif1, self.classif2 = (classifier(c.fused_ch) for _ in range(3))
        self._init_weights()

    def _init_weights(self) -> None:
        # He-style normal init of convolutions by fan-out of the kernel, BN at identity (GwcNet lineage)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
                n = math.prod(m.kernel_size) * m.out_channels
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
            elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    # -- forward -----------------------------------------------------------------------------------
    def _features(self, left: torch.Tensor, right: torch.Tensor):
        if self.training:  # separate passes: BatchNorm statistics per view, as the authors train
            return self.feature_extraction(left), self.feature_extraction(right)
        both = self.feature_extraction(torch.cat((left, right), 0))
        b = left.shape[0]
        return {k: v[:b] for k, v in both.items()}, {k: v[b:] for k, v in both.items()}

    def _fused_stage(self, fl: dict, fr: dict, size: tuple[int, int], outputs: list):
        c = self.config
        first8 = self.fused_range[0] // 8
        count8 = (self.fused_range[1] - self.fused_range[0]) // 8
        volumes = [cost.fused_volume(fl, fr, level, first8 // 2 ** i, count8 // 2 ** i, c.groups)
                   for i, level in enumerate((4, 5, 6))]
        costs = []
        for (first, second), volume in zip(((self.dres0, self.dres1), (self.dres0_5, self.dres1_5),
                                            (self.dres0_6, self.dres1_6)), volumes):
            costs.append(residual(second, first(volume)))
        merged = self.combine1(*costs)
        refined = self.dres3(merged)
        prob, disp, values = cost.regress_grid(self.classif2(refined).squeeze(1), first8)
        if self.training:
            # the two auxiliary costs are upsampled to full resolution (disparity axis included)
            # before their softmax, as the authors train; the final one is regressed, then upsampled
            for head, volume in ((self.classif0, costs[0]), (self.classif1, merged)):
                outputs.append(cost.regress_full_resolution(head(volume), first8, 8, size))
            outputs.append(cost.upsample_disparity(disp, 8, size))
        return prob, disp, values

    def _next_range(self, prob, disp, values, gamma, beta, size, scale: int, inner: int):
        """Samples at the next (2× finer) level from d̂ ± ((s + 1)σ + ε) of this level."""
        centre = disp.detach()
        sigma = cost.spread(prob, values, centre)
        lower = centre - (gamma + 1) * sigma - beta  # the authors' operation order (see search_range)
        upper = centre + (gamma + 1) * sigma + beta
        lower = F.interpolate(lower * 2, size, mode="bilinear", align_corners=True)
        upper = F.interpolate(upper * 2, size, mode="bilinear", align_corners=True)
        lo, hi = stage_clamp(self.disp_range, scale, self.range_clamp)
        lower, upper = cost.search_range(lower, upper, inner + 1, lo, hi)
        return cost.uniform_samples(lower, upper, inner, integer=not self.differentiable_range)

    def _cascade_stage(self, tag: str, level: int, groups: int, fl: dict, fr: dict, samples, size, outputs: list):
        volume = cost.cascade_volume(fl, fr, level, samples, groups, bilinear=self.differentiable_range)
        cost0 = residual(getattr(self, f"confidence1_{tag}"), getattr(self, f"confidence0_{tag}")(volume))
        mid = getattr(self, f"confidence2_{tag}")(cost0)
        out = getattr(self, f"confidence3_{tag}")(mid)
        prob, disp = cost.regress_samples(getattr(self, f"confidence_classif1_{tag}")(out).squeeze(1), samples)
        if self.training:
            scale = 2 ** (level - 1)
            for head, vol in (("classif0", cost0), ("classifmid", mid)):
                logits = getattr(self, f"confidence_{head}_{tag}")(vol).squeeze(1)
                outputs.append(cost.upsample_disparity(cost.regress_samples(logits, samples)[1], scale, size))
            outputs.append(cost.upsample_disparity(disp, scale, size))
        return prob, disp

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        h, w = left.shape[-2:]
        # zero padding at the bottom and right (the authors' choice) keeps column indices unchanged
        left, right = pad_to_divisor(left, right, DIVISOR, mode="constant")
        hp, wp = left.shape[-2:]
        fl, fr = self._features(left, right)
        c = self.config
        raw: list[torch.Tensor] = []
        prob8, disp8, values8 = self._fused_stage(fl, fr, (hp, wp), raw)
        samples4 = self._next_range(prob8, disp8, values8, self.gamma_s3, self.beta_s3, (hp // 4, wp // 4), 4,
                                    c.samples4)
        prob4, disp4 = self._cascade_stage("s3", 3, c.groups, fl, fr, samples4, (hp, wp), raw)
        samples2 = self._next_range(prob4, disp4, samples4, self.gamma_s2, self.beta_s2, (hp // 2, wp // 2), 2,
                                    c.samples2)
        prob2, disp2 = self._cascade_stage("s2", 2, c.groups // 2, fl, fr, samples2, (hp, wp), raw)

        final = crop_to(cost.upsample_disparity(disp2, 2, (hp, wp)), h, w)
        sigma2 = cost.spread(prob2, samples2, disp2.detach())
        extras = {"uncertainty": crop_to(cost.upsample_disparity(sigma2, 2, (hp, wp)), h, w),
                  "fused_range": self.fused_range}
        # training: nine full-resolution predictions, coarse stage first (the authors' order and loss)
        multiscale = [ScalePrediction(crop_to(disp, h, w), 1, name) for name, disp in zip(OUTPUT_NAMES, raw)]
        return StereoOutput(final, multiscale, extras)


# -- the factory of every variant -------------------------------------------------------------------
_CONFIG_KEYS = {f.name for f in fields(CFNetConfig)}


def build(disp_range=(0, 256), in_chans: int = 3, width: float = 1.0, differentiable_range: bool = False,
          range_clamp: str = "authors", **config) -> CFNet:
    """CFNet at ``width`` × the published channels (1.0: 23.05 M parameters, the authors' checkpoints load
    strictly), with any :class:`CFNetConfig` field overridden (e.g. ``samples4``)."""
    unknown = set(config) - _CONFIG_KEYS
    if unknown:
        raise RsadaptError(f"cfnet: unknown argument(s) {', '.join(sorted(unknown))}; known: width, "
                           f"differentiable_range, range_clamp, {', '.join(sorted(_CONFIG_KEYS))}")
    return CFNet(disp_range=disp_range, in_chans=in_chans, config=replace(CFNetConfig().scaled(width), **config),
                 differentiable_range=differentiable_range, range_clamp=range_clamp)
