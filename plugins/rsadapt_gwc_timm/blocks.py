"""Blocks of gwc_timm: a built-in residual backbone, a feature neck to 1/4, the group-wise
correlation volume over [0, D) and a 3D hourglass."""
from __future__ import annotations


import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(in_ch: int, out_ch: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False), nn.BatchNorm2d(out_ch),
                         nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    """ResNet basic block; a strided 1×1 projection when the shape changes."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(in_ch, out_ch, stride)
        self.conv2 = nn.Sequential(nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False), nn.BatchNorm2d(out_ch))
        self.shortcut = (nn.Identity() if stride == 1 and in_ch == out_ch else
                         nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


class BasicBackbone(nn.Module):
    """Small residual CNN returning features at 1/2, 1/4 and 1/8 (``feature_info`` as timm's
    ``features_only`` models: a list of (channels, reduction))."""

    def __init__(self, in_chans: int, width: int = 32) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv_bn_relu(in_chans, width, 2), conv_bn_relu(width, width))
        self.layer1 = nn.Sequential(BasicBlock(width, 2 * width, 2), BasicBlock(2 * width, 2 * width))
        self.layer2 = nn.Sequential(BasicBlock(2 * width, 4 * width, 2), BasicBlock(4 * width, 4 * width))
        self.feature_info = [(width, 2), (2 * width, 4), (4 * width, 8)]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f2 = self.stem(x)
        f4 = self.layer1(f2)
        return [f2, f4, self.layer2(f4)]


class QuarterNeck(nn.Module):
    """Projects the backbone levels with reduction 4…16 to ``out_ch`` (1×1), upsamples them to 1/4,
    sums, then a 3×3 conv: one matching feature at 1/4 whatever the backbone."""

    def __init__(self, feature_info: list[tuple[int, int]], out_ch: int) -> None:
        super().__init__()
        self.levels = [i for i, (_, r) in enumerate(feature_info) if 4 <= r <= 16]
        if not any(feature_info[i][1] == 4 for i in self.levels):
            raise ValueError("backbone has no stride-4 feature level")
        self.proj = nn.ModuleList(nn.Conv2d(feature_info[i][0], out_ch, 1, bias=False) for i in self.levels)
        self.fuse = nn.Sequential(nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True),
                                  nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False))

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        quarter = None
        for proj, i in zip(self.proj, self.levels):
            x = proj(feats[i])
            if quarter is None:
                quarter = x
            else:
                quarter = quarter + F.interpolate(x, size=quarter.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(quarter)


def groupwise_correlation_volume(left: torch.Tensor, right: torch.Tensor, groups: int, num_disp: int) -> torch.Tensor:
    """B×G×D×H×W: mean over each channel group of left(x)·right(x − k), k ∈ [0, D); zero where x − k < 0.
    The shifts are windows of one ``unfold`` view of the left-padded right map (no loop over k)."""
    b, c, h, w = left.shape
    windows = F.pad(right, (num_disp - 1, 0)).unfold(3, w, 1)  # B×C×H×D×W, window o ↔ k = D − 1 − o
    lg = left.view(b, groups, c // groups, h, 1, w)
    rg = windows.flip(3).reshape(b, groups, c // groups, h, num_disp, w)
    return (lg * rg).mean(dim=2).permute(0, 1, 3, 2, 4).contiguous()


def conv3d_bn(in_ch: int, out_ch: int, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv3d(in_ch, out_ch, 3, stride, 1, bias=False), nn.BatchNorm3d(out_ch)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class Hourglass3d(nn.Module):
    """Two stride-2 stages (2c, 4c channels) and transposed convs back, with 1×1×1 skips (GwcNet style).
    Pads D, H, W to multiples of 4 and crops back."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.down1 = nn.Sequential(conv3d_bn(ch, 2 * ch, 2), conv3d_bn(2 * ch, 2 * ch))
        self.down2 = nn.Sequential(conv3d_bn(2 * ch, 4 * ch, 2), conv3d_bn(4 * ch, 4 * ch))
        self.up2 = nn.Sequential(nn.ConvTranspose3d(4 * ch, 2 * ch, 4, 2, 1, bias=False), nn.BatchNorm3d(2 * ch))
        self.up1 = nn.Sequential(nn.ConvTranspose3d(2 * ch, ch, 4, 2, 1, bias=False), nn.BatchNorm3d(ch))
        self.skip1 = nn.Sequential(nn.Conv3d(ch, ch, 1, bias=False), nn.BatchNorm3d(ch))
        self.skip2 = nn.Sequential(nn.Conv3d(2 * ch, 2 * ch, 1, bias=False), nn.BatchNorm3d(2 * ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d, h, w = x.shape[-3:]
        pads = ((-w) % 4, (-h) % 4, (-d) % 4)
        if any(pads):
            x = F.pad(x, (0, pads[0], 0, pads[1], 0, pads[2]))
        x1 = self.down1(x)
        x2 = self.down2(x1)
        y = F.relu(self.up2(x2) + self.skip2(x1))
        y = F.relu(self.up1(y) + self.skip1(x))
        return y[:, :, :d, :h, :w]


def soft_argmin(cost: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """B×D×H×W matching cost (lower = better) → B×1×H×W expected candidate."""
    prob = torch.softmax(-cost, dim=1)
    return torch.einsum("bdhw,d->bhw", prob, candidates).unsqueeze(1)
