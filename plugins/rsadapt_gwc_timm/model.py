"""gwc_timm: a compact generic stereo network on any timm ``features_only`` backbone.

backbone → neck to 1/4 → group-wise correlation over [0, maxdisp) at 1/4 → 3D stem + one hourglass →
soft-argmin at 1/4 → bilinear upsample. It accepts **only** ranges [0, maxdisp) on purpose: it is the
"generic network" that ``rsadapt.adapt`` turns into a signed one by shifting the right image.
``maxdisp`` is rounded up to a multiple of 4 (one candidate per 1/4 pixel); ``self.disp_range`` is
``(0, maxdisp)``.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError

from .blocks import (BasicBackbone, Hourglass3d, QuarterNeck, adapt_input_conv, conv3d_bn,
                     groupwise_correlation_volume, soft_argmin)

RANGE_DIVISOR = 4
BUILTIN_BACKBONE = "basic"


def timm_available() -> bool:
    try:
        import timm  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken timm (e.g. torchvision mismatch) counts as missing
        return False
    return True


def check_positive_range(disp_range) -> tuple[int, int]:
    try:
        dmin, dmax = (float(v) for v in disp_range)
    except (TypeError, ValueError):
        raise RsadaptError(f"gwc_timm: disp_range must be (0, maxdisp), got {disp_range!r}") from None
    if dmin < 0:
        raise RsadaptError(f"gwc_timm supports only [0, maxdisp); use rsadapt.adapt for signed ranges "
                           f"(got disp_range={tuple(disp_range)!r})")
    if not math.isfinite(dmax) or dmax <= dmin:
        raise RsadaptError(f"gwc_timm: disp_range must have dmin < dmax, got {tuple(disp_range)!r}")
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
        if not isinstance(in_chans, int) or in_chans < 1:
            raise RsadaptError(f"gwc_timm: in_chans must be a positive integer, got {in_chans!r}")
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
        if not self.timm_backbone:
            self._register_load_state_dict_pre_hook(self._adapt_band_count)

    def _adapt_band_count(self, state_dict, prefix, *args, **kwargs) -> None:
        key = prefix + "backbone.stem.0.0.weight"
        weight = state_dict.get(key)
        if weight is not None and weight.ndim == 4 and weight.shape[1] != self.in_chans:
            state_dict[key] = adapt_input_conv(weight, self.in_chans)

    def _regress(self, head: nn.Module, volume: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        quarter = soft_argmin(head(volume).squeeze(1), self.candidates)
        return F.interpolate(quarter, size=size, mode="bilinear", align_corners=False)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        if left.ndim != 4 or left.shape != right.shape:
            raise RsadaptError(f"gwc_timm: left and right must be B×C×H×W of one shape, got "
                               f"{tuple(left.shape)} and {tuple(right.shape)}")
        if left.shape[1] != self.in_chans:
            raise RsadaptError(f"gwc_timm: built for in_chans={self.in_chans}, got {left.shape[1]} bands")
        b, _, h, w = left.shape
        ph, pw = (-h) % self.divisor, (-w) % self.divisor
        pair = torch.cat([left, right], dim=0)
        if ph or pw:
            pair = F.pad(pair, (0, pw, 0, ph), mode="replicate")
        feats = self.neck(self.backbone(pair))
        volume = groupwise_correlation_volume(feats[:b], feats[b:], self.groups, self.num_disp)
        volume = self.stem3d(volume)
        refined = self.hourglass(volume)
        size = (h + ph, w + pw)
        final = self._regress(self.head, refined, size)[:, :, :h, :w]
        if not self.training:
            return StereoOutput(disparity=final)
        stem = self._regress(self.head_stem, volume, size)[:, :, :h, :w]
        return StereoOutput(disparity=final, multiscale=[ScalePrediction(stem, 1, "stem"),
                                                         ScalePrediction(final, 1, "hourglass")])


# --- factories ------------------------------------------------------------------------------------
_ARGS = {"backbone", "pretrained_backbone", "backbone_width", "feature_ch", "groups", "volume_ch"}


def _build(disp_range, in_chans, defaults: dict, kwargs: dict) -> GwcTimm:
    unknown = set(kwargs) - _ARGS
    if unknown:
        raise RsadaptError(f"gwc_timm: unknown argument(s) {', '.join(sorted(unknown))}")
    return GwcTimm(disp_range=disp_range, in_chans=in_chans, **{**defaults, **kwargs})


def gwc_timm(disp_range=(0, 64), in_chans: int = 3, **kwargs) -> GwcTimm:
    """timm resnet18 backbone when timm is importable, else the built-in one."""
    return _build(disp_range, in_chans, {}, kwargs)


def gwc_timm_lite(disp_range=(0, 64), in_chans: int = 3, **kwargs) -> GwcTimm:
    return _build(disp_range, in_chans, {"backbone": BUILTIN_BACKBONE, "backbone_width": 16, "feature_ch": 48,
                                         "groups": 12, "volume_ch": 16}, kwargs)


def gwc_timm_tiny(disp_range=(0, 64), in_chans: int = 3, **kwargs) -> GwcTimm:
    return _build(disp_range, in_chans, {"backbone": BUILTIN_BACKBONE, "backbone_width": 8, "feature_ch": 16,
                                         "groups": 4, "volume_ch": 8}, kwargs)
