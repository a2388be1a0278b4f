"""Parallax-attention maps from PAM costs: signed-band masking, softmax, validity masks, regression.

Band: at a stage of scale s (16, 8, 4) the full-resolution range [dmin, dmax) becomes the stage
candidates d_s = x − x' whose full-resolution value d_s·s lies in it, ``[ceil(dmin / s), ceil(dmax / s))``
(a range narrower than one stage pixel keeps the one candidate below it). The original keeps
``0 ≤ d_s < max_disp // s`` (a lower-triangular band), which this equals for ``(0, D)`` with D a
multiple of 16; its ``max_disp = 0`` (no upper bound) is ``(0, W)`` for inputs W px wide. With no
range the attention spans the whole row in both directions.

Softmax: as the original, the row maximum subtracted before ``exp`` is taken with the entries outside
the band set to 0, and the normalisation adds 1e-8 — so a row whose band costs are all far below 0
gets (almost) no attention, exactly as theirs.

Validity (as the original): a pixel of one view is valid where the attention it *receives* from the
other view, summed over that view's row, exceeds 0.1; the invalid set is then closed with a disk of
radius 3 (binary dilation then erosion, the image border counting as invalid for the erosion, as
skimage's ``binary_closing``). The original also drops invalid blobs < 20 px and fills valid holes
< 10 px (connected components, on the CPU through numpy); that step is left out here — it needs a
device→host copy per call and changes a few isolated pixels only.
The reference outputs of ``../shared/reference`` skip the whole clean-up (closing included);
``PASMNet(valid_closing=False)`` reproduces them.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

VALID_THRESHOLD = 0.1
CLOSING_RADIUS = 3
_BAND_CACHE: dict[tuple, torch.Tensor] = {}
_DISK_CACHE: dict[tuple, torch.Tensor] = {}


def stage_band(disp_range: tuple[int, int] | None, scale: int) -> tuple[int, int] | None:
    """Candidate disparities [lo, hi) at 1/``scale`` resolution for a full-resolution range."""
    if disp_range is None:
        return None
    dmin, dmax = disp_range
    lo, hi = -(-dmin // scale), -(-dmax // scale)
    if hi <= lo:
        lo = dmin // scale
        hi = lo + 1
    return lo, hi


def band_mask(width: int, band: tuple[int, int], device: torch.device) -> torch.Tensor:
    """Boolean 2×1×1×W×W masks for the stacked directions: [0] True where x − x' ∈ [lo, hi) for a
    left row x and right column x'; [1] the transpose (right row x', left column x). Built once per
    (width, band, device) and cached: the masks are constants of the input size."""
    key = (width, band, str(device))
    mask = _BAND_CACHE.get(key)
    if mask is None:
        x = torch.arange(width, device=device)
        d = x.view(-1, 1) - x.view(1, -1)
        left = (d >= band[0]) & (d < band[1])
        mask = torch.stack((left, left.t())).view(2, 1, 1, width, width)
        if len(_BAND_CACHE) > 64:
            _BAND_CACHE.clear()
        _BAND_CACHE[key] = mask
    return mask


def band_softmax(cost: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Row softmax of ``cost`` (…×W×W) restricted to ``mask``, computed as the original does: entries
    outside the band count as 0 for the row maximum, are 0 after ``exp``, and the row sum gets 1e-8
    (a row with no candidate inside the image is all zeros)."""
    if mask is None:
        return torch.softmax(cost, -1)
    inside = cost.masked_fill(~mask, 0.0)
    row_max = inside.amax(-1, keepdim=True).detach()
    weights = torch.exp(inside - row_max).masked_fill(~mask, 0.0)
    return weights / (weights.sum(-1, keepdim=True) + 1e-8)


def _disk(radius: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    key = (radius, str(device), dtype)
    disk = _DISK_CACHE.get(key)
    if disk is None:
        r = torch.arange(-radius, radius + 1, device=device)
        disk = ((r.view(-1, 1) ** 2 + r.view(1, -1) ** 2) <= radius ** 2).to(dtype).view(1, 1, 2 * radius + 1, -1)
        _DISK_CACHE[key] = disk
    return disk


def close_invalid(invalid: torch.Tensor, radius: int = CLOSING_RADIUS) -> torch.Tensor:
    """Binary closing of a B×1×H×W {0, 1} float mask with a disk (dilation, then erosion)."""
    disk = _disk(radius, invalid.device, invalid.dtype)
    area = float(disk.sum())
    dilated = (F.conv2d(invalid, disk, padding=radius) > 0.5).to(invalid.dtype)
    padded = F.pad(dilated, (radius,) * 4, value=1.0)
    return (F.conv2d(padded, disk) > area - 0.5).to(invalid.dtype)


def valid_mask(att_other: torch.Tensor, closing: bool = True) -> torch.Tensor:
    """B×1×H×W float {0, 1}: pixels of *this* view that receive enough attention from the other
    view. ``att_other[b, y, x_other, x_this]`` is the other view's attention (rows sum to 1).
    ``closing=False`` skips the morphological clean-up (the reference outputs are made that way)."""
    received = att_other.detach().sum(-2).unsqueeze(1)
    invalid = (received <= VALID_THRESHOLD).to(att_other.dtype)
    return 1.0 - (close_invalid(invalid) if closing else invalid)


def expected_disparity(att: torch.Tensor) -> torch.Tensor:
    """B×1×H×W: x − Σ_x' att[b, y, x, x']·x' (left attention over right pixels), in stage pixels."""
    w = att.shape[-1]
    index = torch.arange(w, device=att.device, dtype=att.dtype)
    return (index - torch.matmul(att, index)).unsqueeze(1)


FILL_DECAY = 1.0 + 1e-4  # the original's partial-conv normaliser: each filled pixel is its source / (1 + 1e-4)


def fill_invalid(disp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Replace invalid pixels by the nearest valid one on their left in the same row, else on their
    right (rows without a valid pixel become 0), divided by ``FILL_DECAY`` once per pixel of distance:
    the original's two partial-convolution sweeps, vectorised with cumulative max/min of indices
    instead of a loop over columns."""
    w = disp.shape[-1]
    is_valid = valid > 0.5
    index = torch.arange(w, device=disp.device).expand_as(disp)
    from_left = torch.where(is_valid, index, torch.full_like(index, -1)).cummax(-1).values
    from_right = torch.where(is_valid, index, torch.full_like(index, w)).flip(-1).cummin(-1).values.flip(-1)
    decay = torch.tensor(FILL_DECAY, dtype=disp.dtype, device=disp.device)
    left_val = disp.gather(-1, from_left.clamp(min=0)) / decay.pow((index - from_left).to(disp.dtype))
    right_val = disp.gather(-1, from_right.clamp(max=w - 1)) / decay.pow((from_right - index).to(disp.dtype))
    fill = torch.where(from_left >= 0, left_val, torch.where(from_right < w, right_val, torch.zeros_like(disp)))
    return torch.where(is_valid, disp, fill)


def stage_outputs(cost: torch.Tensor, band: tuple[int, int] | None, *, full: bool, closing: bool = True):
    """From stacked costs 2B×h×w×w of one stage to its attention maps, masks and disparity.

    Returns ``disp`` (B×1×h×w, stage pixels, invalid pixels filled) and, when ``full``, also
    ``(att_lr, att_rl)``, ``(cycle_left, cycle_right)`` and ``(valid_left, valid_right)``.
    """
    half, h, w = cost.shape[0] // 2, cost.shape[1], cost.shape[-1]
    if band is None:
        att = torch.softmax(cost, -1)
    else:
        att = band_softmax(cost.view(2, half, h, w, w), band_mask(w, band, cost.device)).view(2 * half, h, w, w)
    att_lr, att_rl = att[:half], att[half:]
    valid_left = valid_mask(att_rl, closing)
    disp = fill_invalid(expected_disparity(att_lr), valid_left)
    if not full:
        return disp
    valid_right = valid_mask(att_lr, closing)
    cycle_left = torch.matmul(att_lr, att_rl)
    cycle_right = torch.matmul(att_rl, att_lr)
    return disp, (att_lr, att_rl), (cycle_left, cycle_right), (valid_left, valid_right)
