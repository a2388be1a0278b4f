"""Horizontal warping and left-right consistency, in the project's convention (x_right = x_left − d)."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def sample_columns(source: torch.Tensor, columns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear ``source[..., y, columns[y, x]]`` for B×C×H×W ``source`` and B×1×H×W column positions.

    Returns the samples and a B×1×H×W bool mask of positions inside [0, W−1]. Non-finite source values
    would poison both neighbours through the bilinear weights, so they are returned as NaN only where
    a neighbour used is non-finite.
    """
    b, _, h, w = source.shape
    finite = torch.isfinite(source).all(dim=1, keepdim=True)
    clean = torch.where(torch.isfinite(source), source, torch.zeros_like(source))
    xs = 2.0 * columns / max(w - 1, 1) - 1.0
    ys = torch.linspace(-1.0, 1.0, h, device=source.device, dtype=columns.dtype).view(1, 1, h, 1).expand_as(columns)
    grid = torch.cat([xs, ys], dim=1).permute(0, 2, 3, 1)
    sampled = F.grid_sample(clean, grid, mode="bilinear", padding_mode="border", align_corners=True)
    inside = (columns >= 0) & (columns <= w - 1)
    if not bool(finite.all()):
        bad = F.grid_sample((~finite).to(source.dtype), grid, mode="bilinear", padding_mode="border",
                            align_corners=True) > 0
        sampled = sampled.masked_fill(bad.expand_as(sampled), float("nan"))
    return sampled, inside


def _columns(disp: torch.Tensor, sign: float) -> torch.Tensor:
    w = disp.shape[-1]
    x = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, 1, w)
    return x + sign * disp


def warp_right_to_left(right: torch.Tensor, disp_left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ĩ(x) = R(x − d_l(x)): the right image seen from the left view, with the in-frame mask."""
    return sample_columns(right, _columns(disp_left, -1.0))


def warp_left_to_right(left: torch.Tensor, disp_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """L(x + d_r(x)): the left image seen from the right view, with the in-frame mask."""
    return sample_columns(left, _columns(disp_right, 1.0))


def lr_difference(disp_left: torch.Tensor, disp_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d_l(x) − d_r(x − d_l(x)) on the left grid, and where it is defined (in frame, finite)."""
    d_r_at, inside = warp_right_to_left(disp_right, disp_left)
    diff = disp_left - d_r_at
    return diff, inside & torch.isfinite(diff)


def rl_difference(disp_left: torch.Tensor, disp_right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d_r(x) − d_l(x + d_r(x)) on the right grid, and where it is defined."""
    d_l_at, inside = warp_left_to_right(disp_left, disp_right)
    diff = disp_right - d_l_at
    return diff, inside & torch.isfinite(diff)


def occlusion_mask(disp_left: torch.Tensor, disp_right: torch.Tensor, tau: float = 1.0) -> torch.Tensor:
    """True where a left pixel is occluded (or leaves the frame): |d_l(x) − d_r(x − d_l(x))|² ≥ τ.

    ``tau`` is in squared full-resolution pixels when the disparities are; the losses pass disparities
    at their own scale, so τ applies to the pixels of that scale.
    """
    diff, defined = lr_difference(disp_left, disp_right)
    return ~defined | (diff.nan_to_num(float("inf")) ** 2 >= tau)
