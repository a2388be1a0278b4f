"""Building blocks of PASMNet (Wang et al., TPAMI 2020): residual encoder/decoder blocks, the
hourglass feature net, parallax-attention blocks, the cascaded parallax-attention module and the
hourglass refinement with its confidence head.

Module and attribute names follow the authors' layout (``E0``…, ``body``, ``pab1``…, ``b2``) so the
state_dict keys equal theirs and their checkpoints load with ``strict=True``.

Performance notes: the two views travel stacked on the batch axis ([left; right]). In eval mode
BatchNorm uses running statistics, so both views share one batched call of every conv (``shared``),
which halves the kernel launches and gives the GEMMs a larger batch; both attention directions are one
batched matmul. In train mode each conv runs once per view, as in the original, so BatchNorm batch
statistics never mix the two views.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def _conv_bn_lrelu(cin: int, cout: int, kernel: int, stride: int = 1, bias: bool = False) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=bias), nn.BatchNorm2d(cout),
                         nn.LeakyReLU(0.1, inplace=True))


def upsample_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Bilinear upsampling to ``ref``'s size. For an exact ×2 this equals the original's
    ``scale_factor=2``; the size form also handles the 1/32 level of inputs that are multiples of
    16 but not 32 (odd 1/16 maps), which the original cannot take."""
    return F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)


def swap_views(x: torch.Tensor) -> torch.Tensor:
    """[left; right] stacked on the batch axis → [right; left]."""
    half = x.shape[0] // 2
    return torch.cat((x[half:], x[:half]), 0)


def shared(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply ``module`` to the stacked views [left; right]: one call in eval mode, one per view in
    train mode (so BatchNorm statistics stay per view, as in the original)."""
    if not module.training:
        return module(x)
    half = x.shape[0] // 2
    return torch.cat((module(x[:half]), module(x[half:])), 0)


class ResB(nn.Module):
    """conv3×3-BN-LReLU-conv3×3-BN plus identity, then LReLU(0.1)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.lrelu = nn.LeakyReLU(0.1, inplace=True)
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels),
            nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lrelu(self.body(x) + x)


class EncoderB(nn.Module):
    """A 3×3 conv (stride 2 when ``downsample``) then ``n_blocks`` residual blocks."""

    def __init__(self, n_blocks: int, cin: int, cout: int, downsample: bool = False) -> None:
        super().__init__()
        layers = [_conv_bn_lrelu(cin, cout, 3, 2 if downsample else 1)]
        layers += [ResB(cout) for _ in range(n_blocks)]
        self.body = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class DecoderB(nn.Module):
    """A 1×1 conv fusing the concatenated skip, then ``n_blocks`` residual blocks."""

    def __init__(self, n_blocks: int, cin: int, cout: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv_bn_lrelu(cin, cout, 1), *[ResB(cout) for _ in range(n_blocks)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class Hourglass(nn.Module):
    """Feature net. ``channels`` (c0…c4) at scales 1/2…1/32; returns the decoder maps at 1/16, 1/8,
    1/4 (channels c3, c2, c1) for the attention stages, and the encoder's 1/4 map (c1) for refinement."""

    def __init__(self, channels: tuple[int, ...], in_chans: int = 3) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = channels
        self.E0 = EncoderB(1, in_chans, c0, downsample=True)   # 1/2
        self.E1 = EncoderB(1, c0, c1, downsample=True)         # 1/4
        self.E2 = EncoderB(1, c1, c2, downsample=True)         # 1/8
        self.E3 = EncoderB(1, c2, c3, downsample=True)         # 1/16
        self.E4 = EncoderB(1, c3, c4, downsample=True)         # 1/32
        self.D0 = EncoderB(1, c4, c4, downsample=False)        # 1/32
        self.D1 = DecoderB(1, c4 + c3, c3)                     # 1/16
        self.D2 = DecoderB(1, c3 + c2, c2)                     # 1/8
        self.D3 = DecoderB(1, c2 + c1, c1)                     # 1/4

    def forward(self, x: torch.Tensor):
        e1 = self.E1(self.E0(x))
        e2 = self.E2(e1)
        e3 = self.E3(e2)
        d0 = self.D0(self.E4(e3))
        d1 = self.D1(torch.cat((upsample_to(d0, e3), e3), 1))
        d2 = self.D2(torch.cat((upsample_to(d1, e2), e2), 1))
        d3 = self.D3(torch.cat((upsample_to(d2, e1), e1), 1))
        return (d1, d2, d3), e1


class PAB(nn.Module):
    """Parallax-attention block: a shared residual head, then query/key 1×1 convs whose row-wise
    products (scaled by 1/C) are added to the incoming costs of both directions.

    Both views travel stacked on the batch axis, [left; right]. Costs are stacked the same way:
    ``cost[b, y, x, x']`` for b < B scores left pixel x against right pixel x' (the original's
    ``cost_right2left``); for b ≥ B, right pixel x against left pixel x' (``cost_left2right``)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.head = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=True), nn.BatchNorm2d(channels),
            nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(channels, channels, 3, 1, 1, bias=True), nn.BatchNorm2d(channels),
            nn.LeakyReLU(0.1, inplace=True))
        self.query = nn.Sequential(nn.Conv2d(channels, channels, 1, 1, 0, bias=True), nn.BatchNorm2d(channels))
        self.key = nn.Sequential(nn.Conv2d(channels, channels, 1, 1, 0, bias=True), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor, cost: torch.Tensor):
        """``x``: stacked views 2B×C×H×W; ``cost``: stacked costs 2B×H×W×W."""
        fea = shared(self.head, x)
        query = shared(self.query, fea).permute(0, 2, 3, 1)             # 2B×H×W×C
        key = swap_views(shared(self.key, fea)).permute(0, 2, 1, 3)      # 2B×H×C×W (other view)
        # one batched GEMM per image row and view, scaled by 1/C as in the original
        cost = torch.matmul(query, key).mul_(1.0 / x.shape[1]).add_(cost)
        return x + fea, cost


class PAMStage(nn.Module):
    """Four parallax-attention blocks at one scale."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.pab1 = PAB(channels)
        self.pab2 = PAB(channels)
        self.pab3 = PAB(channels)
        self.pab4 = PAB(channels)

    def forward(self, x: torch.Tensor, cost: torch.Tensor):
        for block in (self.pab1, self.pab2, self.pab3, self.pab4):
            x, cost = block(x, cost)
        return x, cost


def upsample_cost(cost: torch.Tensor) -> torch.Tensor:
    """B×H×W×W → B×2H×2W×2W, trilinear: the (x, x') plane doubles with the image, so a disparity of
    k at this scale becomes 2k at the next one, as the coarse-to-fine cascade requires."""
    return F.interpolate(cost.unsqueeze(1), scale_factor=2, mode="trilinear", align_corners=False).squeeze(1)


class CascadedPAM(nn.Module):
    """Three attention stages (1/16, 1/8, 1/4 with ``channels`` c_a, c_b, c_c); the features and costs
    of a stage are upsampled ×2 and fused (1×1 bottlenecks ``b2``, ``b3``) into the next one."""

    def __init__(self, channels: tuple[int, int, int]) -> None:
        super().__init__()
        ca, cb, cc = channels
        self.stage1 = PAMStage(ca)
        self.stage2 = PAMStage(cb)
        self.stage3 = PAMStage(cc)
        self.b2 = _conv_bn_lrelu(ca + cb, cb, 1, bias=True)
        self.b3 = _conv_bn_lrelu(cb + cc, cc, 1, bias=True)

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """``features``: stacked-view maps at 1/16, 1/8, 1/4. Returns the stacked costs (2B×h×w×w)
        of the three stages; rows [:B] are left-view costs, rows [B:] right-view costs."""
        b2, _, h, w = features[0].shape
        x, cost = self.stage1(features[0], features[0].new_zeros(b2, h, w, w))
        costs = [cost]
        for stage, bottleneck, skip in ((self.stage2, self.b2, features[1]), (self.stage3, self.b3, features[2])):
            x = shared(bottleneck, torch.cat((upsample_to(x, skip), skip), 1))
            x, cost = stage(x, upsample_cost(cost))
            costs.append(cost)
        return costs


class Refinement(nn.Module):
    """Hourglass refinement from the 1/4 disparity and the left encoder features to full resolution.

    Output = (1 − conf)·up4(initial) + conf·residual_head, with conf = sigmoid(confidence head), as the
    authors fuse. Disparities enter divided by 2⁵ and leave multiplied by 2⁷ (2⁵ × the ×4 upsampling),
    so the result is in full-resolution pixels. The original clamps the head to ≥ 0 (d ≥ 0 only); here
    to ≥ ``clamp[0]`` (full-resolution dmin) when a range is given, and not at all without one.
    """

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9 = channels
        self.E0 = EncoderB(1, r0 + 1, r0, downsample=False)   # 1/4
        self.E1 = EncoderB(1, r0, r1, downsample=True)        # 1/8
        self.E2 = EncoderB(1, r1, r2, downsample=True)        # 1/16
        self.E3 = EncoderB(1, r2, r3, downsample=True)        # 1/32
        self.D0 = EncoderB(1, r4, r4, downsample=False)       # 1/32
        self.D1 = DecoderB(1, r4 + r5, r5)                    # 1/16
        self.D2 = DecoderB(1, r5 + r6, r6)                    # 1/8
        self.D3 = DecoderB(1, r6 + r7, r7)                    # 1/4
        self.D4 = DecoderB(1, r7, r8)                         # 1/2
        self.D5 = DecoderB(1, r8, r9)                         # 1
        self.confidence = nn.Sequential(
            nn.Conv2d(r9, r9, 3, 1, 1, bias=False), nn.BatchNorm2d(r9), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(r9, 1, 3, 1, 1, bias=False), nn.Sigmoid())
        self.disp = nn.Sequential(
            nn.Conv2d(r9, r9, 3, 1, 1, bias=False), nn.BatchNorm2d(r9), nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(r9, 1, 3, 1, 1, bias=False))

    def forward(self, fea: torch.Tensor, disp: torch.Tensor, clamp: tuple[float, float] | None = None):
        """``disp``: B×1×h×w at 1/4, in 1/4-resolution px. Returns (disparity, confidence) at ×4."""
        disp = disp / 2 ** 5
        e0 = self.E0(torch.cat((disp, fea), 1))
        e1 = self.E1(e0)
        e2 = self.E2(e1)
        d0 = self.D0(self.E3(e2))
        d1 = self.D1(torch.cat((upsample_to(d0, e2), e2), 1))
        d2 = self.D2(torch.cat((upsample_to(d1, e1), e1), 1))
        d3 = self.D3(torch.cat((upsample_to(d2, e0), e0), 1))
        d4 = self.D4(F.interpolate(d3, scale_factor=2, mode="bilinear", align_corners=False))
        d5 = self.D5(F.interpolate(d4, scale_factor=2, mode="bilinear", align_corners=False))
        confidence = self.confidence(d5)
        residual = self.disp(d5)
        if clamp is not None:  # below only, as the original's clamp at 0
            residual = residual.clamp(min=clamp[0] / 2 ** 7)
        initial = F.interpolate(disp, scale_factor=4, mode="bilinear", align_corners=False)
        return (initial * (1 - confidence) + residual * confidence) * 2 ** 7, confidence
