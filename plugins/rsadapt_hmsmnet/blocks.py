"""Building blocks of HMSMNet (He et al., 2022): Siamese dilated residual features, signed concat
cost volumes, 3D hourglasses, channel-attention fusion, softmax(-cost) regression, refinement.

Written from the paper and the authors' Keras code (github Sheng029/HMSM-Net, ``US3D/HMSMNet``); channel
layout is PyTorch's B×C×D×H×W throughout. Two settings choose between their Keras semantics and the
plugin's earlier PyTorch ones (docs/fidelity.md, HMSMNet): ``padding`` — ``"keras"`` pads the stride-2 convs
as TensorFlow's ``'same'`` (one pixel more at the bottom/right: :mod:`rsadapt.nn.tf_ops`), ``"symmetric"``
as ``nn.Conv2d(padding=k // 2)`` — and the batch-norm ``eps`` (Keras 1e-3, PyTorch 1e-5). Stride-1 convs
and the transposed convs (kernel 4, stride 2) are the same either way.
"""
from __future__ import annotations


import torch
import torch.nn.functional as F
from torch import nn

from rsadapt.nn import single_output_conv3d
from rsadapt.nn.fastpath import ConvBnAct, folded_cached, fused_conv, onednn_inference
from rsadapt.nn.tf_ops import KERAS_BN_EPS, Conv2dSame, Conv3dSame

# The authors' Keras code uses LeakyReLU(0.2) in the 3D part, ReLU in the 2D features, and Keras's
# default LeakyReLU (slope 0.3) in the refinement.
LEAKY_SLOPE = 0.2
REFINE_SLOPE = 0.3
PADDINGS = ("keras", "symmetric")
# The refinement's image gradients: "authors" is their reader's scipy convolve2d(band, [[-1, 0, 1]], 'same'),
# "central" the plugin's own I(x+1) − I(x−1) with replicated borders (see central_gradients).
GRADIENTS = ("authors", "central")
# Outside the image their gradients see raw 0, which their normalisation x / 127.5 − 1 maps to −1.
AUTHORS_OUTSIDE = -1.0


class _ConvBnAct(ConvBnAct):
    """``Sequential(conv, bn[, act])`` (state_dict keys ``.0``/``.1``); at inference BN is folded
    into the conv and the activation (and a residual ``add``, added before it) fused into it
    (:class:`rsadapt.nn.fastpath.ConvBnAct`)."""

    act: str | None = None
    slope: float = LEAKY_SLOPE


def _check(padding: str) -> None:
    if padding not in PADDINGS:
        raise ValueError(f"hmsmnet: padding must be one of {', '.join(PADDINGS)}, got {padding!r}")


class ConvBnAct2d(_ConvBnAct):
    def __init__(self, in_ch: int, out_ch: int, kernel: int, stride: int = 1, dilation: int = 1,
                 act: str | None = "relu", slope: float = LEAKY_SLOPE, padding: str = "keras",
                 eps: float = KERAS_BN_EPS) -> None:
        _check(padding)
        if stride > 1 and padding == "keras":
            conv: nn.Module = Conv2dSame(in_ch, out_ch, kernel, stride, dilation=dilation, bias=False)
        else:  # stride 1, odd kernel: Keras 'same' is this symmetric padding
            conv = nn.Conv2d(in_ch, out_ch, kernel, stride, padding=dilation * (kernel - 1) // 2, dilation=dilation,
                             bias=False)
        layers: list[nn.Module] = [conv, nn.BatchNorm2d(out_ch, eps=eps)]
        if act == "relu":
            layers.append(nn.ReLU(inplace=True))
        elif act == "leaky":
            layers.append(nn.LeakyReLU(slope, inplace=True))
        super().__init__(*layers)
        self.act, self.slope = (act if act in ("relu", "leaky") else None), slope


class ConvBnAct3d(_ConvBnAct):
    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, transposed: bool = False, padding: str = "keras",
                 eps: float = KERAS_BN_EPS) -> None:
        _check(padding)
        if transposed:  # kernel 4, stride 2, padding 1 doubles D, H and W exactly, aligned as Keras 'same'
            conv: nn.Module = nn.ConvTranspose3d(in_ch, out_ch, 4, 2, padding=1, bias=False)
        elif stride > 1 and padding == "keras":
            conv = Conv3dSame(in_ch, out_ch, 3, stride, bias=False)
        else:
            conv = nn.Conv3d(in_ch, out_ch, 3, stride, padding=1, bias=False)
        super().__init__(conv, nn.BatchNorm3d(out_ch, eps=eps), nn.LeakyReLU(LEAKY_SLOPE, inplace=True))
        self.act, self.slope = "leaky", LEAKY_SLOPE


class ResidualBlock(nn.Module):
    """Two dilated 3×3 conv+BN (ReLU between), identity shortcut, ReLU after the sum."""

    def __init__(self, channels: int, dilation: int, eps: float = KERAS_BN_EPS) -> None:
        super().__init__()
        self.conv1 = ConvBnAct2d(channels, channels, 3, dilation=dilation, act="relu", eps=eps)
        self.conv2 = ConvBnAct2d(channels, channels, 3, dilation=dilation, act=None, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.conv2[1].training and onednn_inference(x):  # sum and ReLU fused into conv2
            conv, bn = self.conv2[0], self.conv2[1]
            weight, bias = folded_cached(self.conv2, conv.weight, bn, 0, memory_format=torch.channels_last)
            return fused_conv(self.conv1(x), conv, weight, bias, "relu", 0.0, add=x)
        return F.relu(self.conv2(self.conv1(x)) + x)


class FeatureExtractor(nn.Module):
    """Shared 2D features: 5×5/2 (w) → 5×5/2 (2w) → dilated residual blocks at 2w → three average-pool
    branches (1/4, 1/8, 1/16) each projected to w channels by a 1×1 conv."""

    def __init__(self, in_chans: int, width: int, dilations: tuple[int, ...], padding: str = "keras",
                 eps: float = KERAS_BN_EPS) -> None:
        super().__init__()
        self.conv1 = ConvBnAct2d(in_chans, width, 5, stride=2, padding=padding, eps=eps)
        self.conv2 = ConvBnAct2d(width, 2 * width, 5, stride=2, padding=padding, eps=eps)
        self.blocks = nn.Sequential(*[ResidualBlock(2 * width, d, eps) for d in dilations])
        self.branches = nn.ModuleList(nn.Conv2d(2 * width, width, 1) for _ in range(3))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.blocks(self.conv2(self.conv1(x)))
        return [branch(F.avg_pool2d(x, pool) if pool > 1 else x)
                for branch, pool in zip(self.branches, (1, 2, 4))]


def concat_cost_volume(left: torch.Tensor, right: torch.Tensor, kmin: int, kmax: int) -> torch.Tensor:
    """B×2C×D×H×W volume over the signed candidates k ∈ [kmin, kmax) (feature pixels): channel
    block one is the left feature at x, block two the right feature at x − k; where x − k leaves the
    image both halves are zero (as the authors' Keras code pads the pair).

    Built without a loop over k: the right map is zero-padded so that every shift is a window of one
    ``unfold`` view, the left half is selected by a D×W in-image mask, and both are written once into
    a B×D×H×W×2C buffer, returned as its channels-last B×2C×D×H×W view (the 3D convs' layout).
    """
    b, c, h, w = left.shape
    pad_left, pad_right = max(kmax - 1, 0), max(-kmin, 0)
    padded = F.pad(right, (pad_left, pad_right))
    windows = padded.unfold(3, w, 1)  # B×C×H×O×W view: windows[..., o, x] = padded[..., o + x]
    # right[x − k] = padded[x − k + pad_left]  →  window o = pad_left − k, k ascending = o descending.
    shifted = windows[:, :, :, pad_left - kmax + 1:pad_left - kmin + 1].flip(3).permute(0, 1, 3, 2, 4)
    x = torch.arange(w, device=left.device)
    k = torch.arange(kmin, kmax, device=left.device)
    inside = ((x[None, :] - k[:, None]) >= 0) & ((x[None, :] - k[:, None]) < w)  # D×W
    volume = left.new_empty(b, kmax - kmin, h, w, 2 * c).permute(0, 4, 1, 2, 3)
    volume[:, :c] = torch.where(inside[:, None, :], left.unsqueeze(2), left.new_zeros(()))
    volume[:, c:] = shifted
    return volume


def _pad_to_multiple_3d(x: torch.Tensor, multiple: int) -> torch.Tensor:
    d, h, w = x.shape[-3:]
    pd, ph, pw = (-d) % multiple, (-h) % multiple, (-w) % multiple
    if x.shape[0] * ((d + pd) // multiple) * ((h + ph) // multiple) * ((w + pw) // multiple) == 1:
        # the innermost level would hold one value per channel, which batch norm cannot train on
        # (batch 1, small crop, narrow range): give the disparity axis one more block
        pd += multiple
    return F.pad(x, (0, pw, 0, ph, 0, pd)) if pd or ph or pw else x


class Hourglass3d(nn.Module):
    """Encoder-decoder over D×H×W: two 3×3×3 convs at f, two stride-2 stages at 2f, two transposed
    convs back, with additive skips. Pads D, H, W to multiples of 4 (two halvings) and crops back,
    so any volume size (a coarse range of one candidate included) is accepted."""

    def __init__(self, in_ch: int, filters: int, padding: str = "keras", eps: float = KERAS_BN_EPS) -> None:
        super().__init__()
        f2 = 2 * filters
        self.conv1 = ConvBnAct3d(in_ch, filters, eps=eps)
        self.conv2 = ConvBnAct3d(filters, filters, eps=eps)
        self.conv3 = ConvBnAct3d(filters, f2, stride=2, padding=padding, eps=eps)
        self.conv4 = ConvBnAct3d(f2, f2, eps=eps)
        self.conv5 = ConvBnAct3d(f2, f2, stride=2, padding=padding, eps=eps)
        self.conv6 = ConvBnAct3d(f2, f2, eps=eps)
        self.up1 = ConvBnAct3d(f2, f2, transposed=True, eps=eps)
        self.up2 = ConvBnAct3d(f2, filters, transposed=True, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d, h, w = x.shape[-3:]
        x1 = self.conv2(self.conv1(_pad_to_multiple_3d(x, 4)))
        x2 = self.conv4(self.conv3(x1))
        x3 = self.conv6(self.conv5(x2))
        x4 = self.up1(x3) + x2
        x5 = self.up2(x4) + x1
        if x5.shape[-3:] == (d, h, w):
            return x5
        return x5[:, :, :d, :h, :w].clone(memory_format=torch.preserve_format)  # dense, layout kept


class AttentionFusion(nn.Module):
    """Coarse-to-fine fusion: the coarse volume is upsampled ×2 (nearest, D, H and W); a channel
    attention α = σ(MLP(GAP(coarse + fine))) weighs them as α·coarse + (1 − α)·fine."""

    def __init__(self, channels: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = hidden or channels
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, coarse: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
        if onednn_inference(fine) and tuple(fine.shape[-3:]) == tuple(2 * n for n in coarse.shape[-3:]):
            return self._fused_doubling(coarse, fine)
        up = F.interpolate(coarse, size=fine.shape[-3:], mode="nearest")
        squeeze = (up + fine).mean(dim=(2, 3, 4))
        alpha = torch.sigmoid(self.fc2(F.relu(self.fc1(squeeze))))[:, :, None, None, None]
        return fine + alpha * (up - fine)  # = α·up + (1 − α)·fine, one fewer full-size product

    def _fused_doubling(self, coarse: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
        """Inference when ``fine`` is exactly twice ``coarse`` in D, H and W: the upsampled volume is
        never written. Nearest ×2 repeats each coarse value 8 times, so the pooled mean of the sum is
        mean(fine) + mean(coarse), and α·up is added as a broadcast over the 2×2×2 blocks of a view of
        (1 − α)·fine — 3 full-size passes instead of about 12; equal within float noise."""
        b, c, d, h, w = coarse.shape
        squeeze = fine.mean(dim=(2, 3, 4)) + coarse.mean(dim=(2, 3, 4))
        alpha = torch.sigmoid(self.fc2(F.relu(self.fc1(squeeze))))[:, :, None, None, None]
        out = fine * (1 - alpha)
        out.view(b, c, d, 2, h, 2, w, 2).add_((alpha * coarse)[:, :, :, None, :, None, :, None])
        return out


class DisparityRegression(nn.Module):
    """3×3×3 conv to one cost per candidate, softmax(−cost) over the signed candidates, expectation.
    ``scale`` converts candidates (feature pixels) to full-resolution pixels."""

    def __init__(self, channels: int, kmin: int, kmax: int, scale: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, 1, 3, padding=1)
        self.register_buffer("candidates", torch.arange(kmin, kmax, dtype=torch.float32) * scale,
                             persistent=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        if onednn_inference(volume):  # one output channel: per-plane 2D taps (rsadapt.nn)
            cost = single_output_conv3d(volume.contiguous(memory_format=torch.channels_last_3d), self.conv.weight,
                                        self.conv.bias, self.conv.padding).squeeze(1)
        else:
            cost = self.conv(volume).squeeze(1)  # B×D×H×W
        prob = torch.softmax(-cost, dim=1)
        return torch.einsum("bdhw,d->bhw", prob, self.candidates).unsqueeze(1)


def central_gradients(image: torch.Tensor, mode: str = "central") -> tuple[torch.Tensor, torch.Tensor]:
    """Per-band image gradients of the (normalised) bands.

    - ``"central"`` (the plugin's own): gx = I(x+1) − I(x−1), gy = I(y+1) − I(y−1); borders replicate the
      edge pixel.
    - ``"authors"`` (their reader): scipy ``convolve2d(band, [[-1, 0, 1]], 'same')`` and its transpose of the
      raw band, / 127.5. A convolution flips its kernel, so gx = I(x−1) − I(x+1) (the opposite sign), and
      outside the image is raw 0: with their normalisation x / 127.5 − 1 that is this function on the
      normalised band with −1 outside (:data:`AUTHORS_OUTSIDE`).
    """
    if mode == "authors":
        padded = F.pad(image, (1, 1, 1, 1), value=AUTHORS_OUTSIDE)
        return padded[:, :, 1:-1, :-2] - padded[:, :, 1:-1, 2:], padded[:, :, :-2, 1:-1] - padded[:, :, 2:, 1:-1]
    if mode != "central":
        raise ValueError(f"hmsmnet: gradients must be one of {', '.join(GRADIENTS)}, got {mode!r}")
    padded = F.pad(image, (1, 1, 1, 1), mode="replicate")
    gx = padded[:, :, 1:-1, 2:] - padded[:, :, 1:-1, :-2]
    gy = padded[:, :, 2:, 1:-1] - padded[:, :, :-2, 1:-1]
    return gx, gy


class Refinement(nn.Module):
    """Residual refinement of the upsampled disparity from [disparity, left, gx, gy] through five
    dilated conv+BN+LeakyReLU layers (dilations 1, 1, 2, 3, 1) and a 3×3 conv to one channel. The
    disparity (full-resolution px) is upsampled bilinearly as TF 2's ``tf.image.resize`` (half-pixel
    centres); gx, gy are :func:`central_gradients` of ``left`` (``gradients``: whose convention)."""

    def __init__(self, in_chans: int, width: int, dilations: tuple[int, ...] = (1, 1, 2, 3, 1),
                 eps: float = KERAS_BN_EPS, gradients: str = "authors") -> None:
        super().__init__()
        if gradients not in GRADIENTS:
            raise ValueError(f"hmsmnet: gradients must be one of {', '.join(GRADIENTS)}, got {gradients!r}")
        self.gradients = gradients
        layers, ch = [], 1 + 3 * in_chans
        for d in dilations:
            layers.append(ConvBnAct2d(ch, width, 3, dilation=d, act="leaky", slope=REFINE_SLOPE, eps=eps))
            ch = width
        self.convs = nn.Sequential(*layers)
        self.out = nn.Conv2d(width, 1, 3, padding=1)

    def forward(self, disparity: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(disparity, size=left.shape[-2:], mode="bilinear", align_corners=False)
        gx, gy = central_gradients(left, self.gradients)
        return up + self.out(self.convs(torch.cat([up, left, gx, gy], dim=1)))
