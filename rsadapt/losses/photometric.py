"""Image-matching terms of the unsupervised losses, on images scaled to [0, 1].

- ``appearance``: α·(1 − SSIM)/2 + (1 − α)·|I − Ĩ| per pixel (3×3 SSIM, α = 0.85);
- ``census_distance``: 7×7 soft census transform, soft Hamming distance, Charbonnier penalty — robust
  to gain/gamma changes between the views (only the *order* of intensities around a pixel matters);
- ``gradient_distance``: |∂x I − ∂x Ĩ| + |∂y I − ∂y Ĩ| (band mean) — blind to a brightness offset
  between the views (multi-date pairs: season, sun);
- ``edge_aware_smoothness``: |∂d|·exp(−γ|∂I|) in x and y;
- ``shift_rows``: an image moved vertically by a (fractional) number of rows, for the per-pixel
  minimum over candidate vertical alignments of the unsupervised loss.
All maps are per-pixel maps (B×1×H×W) so the caller averages over its own mask.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def unit_scale(left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both views divided by their joint per-sample, per-band maximum: comparable [0, 1] ranges for
    any bit depth, a gain change between the views left visible to the loss (census handles it)."""
    peak = torch.maximum(left.amax(dim=(2, 3), keepdim=True), right.amax(dim=(2, 3), keepdim=True)).clamp_min(1e-6)
    return left / peak, right / peak


def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """3×3 SSIM per pixel and band (reflect padding keeps the size)."""
    pad = lambda t: F.pad(t, (1, 1, 1, 1), mode="reflect")  # noqa: E731
    mu_x = F.avg_pool2d(pad(x), 3, 1)
    mu_y = F.avg_pool2d(pad(y), 3, 1)
    sigma_x = F.avg_pool2d(pad(x * x), 3, 1) - mu_x ** 2
    sigma_y = F.avg_pool2d(pad(y * y), 3, 1) - mu_y ** 2
    sigma_xy = F.avg_pool2d(pad(x * y), 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return (num / den).clamp(-1, 1)


def appearance(image: torch.Tensor, reconstructed: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    dssim = (1 - ssim_map(image, reconstructed)) / 2
    l1 = (image - reconstructed).abs()
    return (alpha * dssim + (1 - alpha) * l1).mean(dim=1, keepdim=True)


def soft_census(image: torch.Tensor, patch: int = 7) -> torch.Tensor:
    """B×patch²×H×W soft census signature of the gray image (values scaled to 0–255 as the constant
    0.81 of the soft sign assumes)."""
    gray = image.mean(dim=1, keepdim=True) * 255.0
    radius = patch // 2
    patches = F.unfold(F.pad(gray, (radius,) * 4, mode="replicate"), patch)
    b, _, h, w = gray.shape
    diff = patches.view(b, patch * patch, h, w) - gray
    return diff / torch.sqrt(0.81 + diff ** 2)


def census_distance(image: torch.Tensor, reconstructed: torch.Tensor, patch: int = 7,
                    charbonnier_eps: float = 1e-2, charbonnier_q: float = 0.45) -> torch.Tensor:
    """Charbonnier of the soft Hamming distance between census signatures (mean over the patch)."""
    sq = (soft_census(image, patch) - soft_census(reconstructed, patch)) ** 2
    hamming = (sq / (0.1 + sq)).mean(dim=1, keepdim=True)
    return (hamming ** 2 + charbonnier_eps ** 2) ** charbonnier_q


def gradient_distance(image: torch.Tensor, reconstructed: torch.Tensor) -> torch.Tensor:
    """Per-pixel L1 distance of the x and y image gradients (forward differences, zero at the last
    row/column), averaged over the bands."""
    diff = image - reconstructed
    gx = F.pad((diff[..., :, 1:] - diff[..., :, :-1]).abs(), (0, 1, 0, 0))
    gy = F.pad((diff[..., 1:, :] - diff[..., :-1, :]).abs(), (0, 0, 0, 1))
    return (gx + gy).mean(dim=1, keepdim=True)


def shift_rows(image: torch.Tensor, rows: float) -> torch.Tensor:
    """``out(y) = image(y − rows)``, linear between rows, edge rows repeated (``rows`` may be
    fractional or negative; 0 returns ``image``)."""
    if rows == 0:
        return image
    h = image.shape[-2]
    ys = torch.arange(h, dtype=image.dtype, device=image.device) - rows
    ys = ys.clamp(0, h - 1)
    y0 = ys.floor().long().clamp(max=h - 1)
    y1 = (y0 + 1).clamp(max=h - 1)
    t = (ys - y0.to(ys.dtype)).view(-1, 1)
    return image[..., y0, :] * (1 - t) + image[..., y1, :] * t


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor, gamma: float = 1.0) -> torch.Tensor:
    """Per-pixel |∂x d|·exp(−γ|∂x I|) + |∂y d|·exp(−γ|∂y I|) (zero-padded at the last row/column)."""
    dx_d = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy_d = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1, keepdim=True)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1, keepdim=True)
    sx = F.pad(dx_d * torch.exp(-gamma * dx_i), (0, 1, 0, 0))
    sy = F.pad(dy_d * torch.exp(-gamma * dy_i), (0, 0, 0, 1))
    return sx + sy


def resize_image(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    return F.interpolate(image, size=size, mode="area")
