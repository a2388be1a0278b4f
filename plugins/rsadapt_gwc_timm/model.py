"""gwc_timm: a compact generic stereo network on any timm ``features_only`` backbone.

backbone → neck to 1/4 → group-wise correlation over [0, maxdisp) at 1/4 → 3D stem + one hourglass →
soft-argmin at 1/4 → bilinear upsample. It accepts **only** ranges [0, maxdisp) on purpose: it is the
"generic network" that ``rsadapt.adapt`` turns into a signed one by shifting the right image.
``maxdisp`` is rounded up to a multiple of 4 (one candidate per 1/4 pixel); ``self.disp_range`` is
``(0, maxdisp)``. The variants are settings of :class:`GwcTimm` registered in the package's ``__init__``;
rsadapt checks the input pair before ``forward`` runs and refits the input conv to another band count on
load (the built-in stem as declared in ``CAPABILITIES.first_conv``; a timm backbone's own stem through
``self.first_conv``).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError
from rsadapt.nn import check_disp_range, crop_to, pad_to_divisor

from . import _BUILTIN, CAPABILITIES
from .blocks import BasicBackbone, Hourglass3d, QuarterNeck, conv3d_bn, groupwise_correlation_volume, soft_argmin

RANGE_DIVISOR = CAPABILITIES.range_divisor
BUILTIN_BACKBONE = _BUILTIN


def timm_available() -> bool:
    try:
        import timm  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken timm (e.g. torchvision mismatch) counts as missing
        return False
    return True


def check_positive_range(disp_range) -> tuple[int, int]:
    """``(0, maxdisp)`` with maxdisp rounded up to the candidate step; a negative dmin points to the adapter."""
    dmin, dmax = check_disp_range(disp_range, "gwc_timm: disp_range")
    if dmin < 0:
        raise RsadaptError(f"gwc_timm supports only [0, maxdisp); use rsadapt.adapt for signed ranges "
                           f"(got disp_range={tuple(disp_range)!r})")
    return 0, RANGE_DIVISOR * math.ceil(dmax / RANGE_DIVISOR)


def build_backbone(name: str, in_chans: int, width: int, pretrained: bool) -> tuple[nn.Module, list, bool]:
    """(module, feature_info as [(channels, reduction)], is_timm)."""
    if name == BUILTIN_BACKBONE:
        if pretrained:
            raise RsadaptError("gwc_timm: the built-in 'basic' backbone has no pretrained weights "
                               "(pretrained_backbone=False)")
        net = BasicBackbone(in_chans, width)
        return net, net.feature_info, False
    if not timm_available():
        raise RsadaptError(f"gwc_timm backbone {name!r} needs timm (pip install 'rsadapt[timm]'); "
                           f"or use backbone='{BUILTIN_BACKBONE}'")
    import timm

    try:
        probe = timm.create_model(name, features_only=True, pretrained=False, in_chans=in_chans)
    except RuntimeError as exc:  # timm raises RuntimeError for unknown names
        raise RsadaptError(f"gwc_timm: unknown timm backbone {name!r} ({exc})") from None
    reductions = probe.feature_info.reduction()
    wanted = tuple(i for i, r in enumerate(reductions) if r <= 16)  # deeper stages are never used
    net = timm.create_model(name, features_only=True, pretrained=pretrained, in_chans=in_chans,
                            out_indices=wanted) if (pretrained or len(wanted) < len(reductions)) else probe
    _drop_blocks_after_the_last_feature(net)
    info = list(zip(net.feature_info.channels(), net.feature_info.reduction()))
    return net, info, True


def _drop_blocks_after_the_last_feature(net: nn.Module) -> None:
    """timm's EfficientNet / MobileNetV3 feature classes run every block whatever ``out_indices`` asks for:
    the 1/32 blocks would cost time and leave parameters without gradients (which DDP refuses). They record
    the block count after which each kept level is taken (``_stage_out_idx`` keys); cut the rest."""
    blocks, taken = getattr(net, "blocks", None), getattr(net, "_stage_out_idx", None)
    if isinstance(blocks, nn.Sequential) and isinstance(taken, dict) and taken and max(taken) < len(blocks):
        net.blocks = blocks[:max(taken)]


class GwcTimm(nn.Module):
    def __init__(self, disp_range=(0, 64), in_chans: int = 3, backbone: str | None = None,
                 pretrained_backbone: bool = False, backbone_width: int = 32, feature_ch: int = 96,
                 groups: int = 24, volume_ch: int = 32) -> None:
        super().__init__()
        if feature_ch % groups:
            raise RsadaptError(f"gwc_timm: feature_ch={feature_ch} is not a multiple of groups={groups}")
        self.disp_range = check_positive_range(disp_range)
        self.in_chans = in_chans
        self.backbone_name = backbone or ("resnet18" if timm_available() else BUILTIN_BACKBONE)
        # The default depends on whether timm imports here: rsadapt.create_model records the resolved
        # name in arch_kwargs (hence in the card), so the card rebuilds this very network elsewhere.
        self.resolved_arch_kwargs = {} if backbone else {"backbone": self.backbone_name}
        if pretrained_backbone:  # the card's weights file holds the trained backbone: a rebuild never downloads
            self.resolved_arch_kwargs["pretrained_backbone"] = False
        self.backbone, info, self.timm_backbone = build_backbone(self.backbone_name, in_chans, backbone_width,
                                                                 pretrained_backbone)
        try:
            self.neck = QuarterNeck(info, feature_ch)
        except ValueError as exc:
            raise RsadaptError(f"gwc_timm: backbone {self.backbone_name!r}: {exc}") from None
        # Pad so that the hourglass (two halvings at 1/4) and the deepest backbone level divide evenly.
        self.divisor = max(16, max(r for _, r in info))
        self.groups = groups
        self.num_disp = self.disp_range[1] // RANGE_DIVISOR
        self.stem3d = nn.Sequential(conv3d_bn(groups, volume_ch), conv3d_bn(volume_ch, volume_ch))
        self.hourglass = Hourglass3d(volume_ch)
        self.head_stem = nn.Sequential(conv3d_bn(volume_ch, volume_ch), nn.Conv3d(volume_ch, 1, 3, 1, 1))
        self.head = nn.Sequential(conv3d_bn(volume_ch, volume_ch), nn.Conv3d(volume_ch, 1, 3, 1, 1))
        self.register_buffer("candidates", torch.arange(self.num_disp, dtype=torch.float32) * RANGE_DIVISOR,
                             persistent=False)
        if self.timm_backbone:  # timm's stem: its first convolution weight, whatever the family names it
            stem = next(n for n, p in self.backbone.named_parameters() if p.dim() == 4)
            self.first_conv = f"backbone.{stem}"

    def _regress(self, head: nn.Module, volume: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        quarter = soft_argmin(head(volume).squeeze(1), self.candidates)
        return F.interpolate(quarter, size=size, mode="bilinear", align_corners=False)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        b, _, h, w = left.shape
        left, right = pad_to_divisor(left, right, self.divisor)
        feats = self.neck(self.backbone(torch.cat([left, right], dim=0)))
        volume = groupwise_correlation_volume(feats[:b], feats[b:], self.groups, self.num_disp)
        volume = self.stem3d(volume)
        refined = self.hourglass(volume)
        size = tuple(left.shape[-2:])
        final = crop_to(self._regress(self.head, refined, size), h, w)
        if not self.training:
            return StereoOutput(disparity=final)
        stem = crop_to(self._regress(self.head_stem, volume, size), h, w)
        return StereoOutput(disparity=final, multiscale=[ScalePrediction(stem, 1, "stem"),
                                                         ScalePrediction(final, 1, "hourglass")])
