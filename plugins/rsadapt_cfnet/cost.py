"""Cost volumes and disparity sampling for CFNet, over signed candidate sets, without Python loops
over disparities.

Units: every function works in pixels *of the resolution it is given* (a 1/4 map's disparities are in
1/4-resolution pixels); the model converts to full-resolution values at its outputs.
Convention: a left pixel at column x matches the right pixel at column x − d.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def _shifted_right_reversed(right: torch.Tensor, first: int, count: int) -> torch.Tensor:
    """View B×C×D×H×W of ``right`` shifted by the candidates in *decreasing* order ``last … first``,
    zero where x − d leaves the image. One padded copy plus ``unfold`` (a strided view): increasing
    candidates would need a negative stride, so callers flip the (smaller) finished volume instead."""
    width = right.shape[-1]
    last = first + count - 1
    pad_left, pad_right = max(last, 0), max(-first, 0)
    padded = F.pad(right, (pad_left, pad_right))
    # window j starts at padded column j: element [j, x] = right[x + j - pad_left], i.e. d = pad_left - j
    windows = padded.unfold(3, width, 1)  # B×C×H×J×W
    offset = pad_left - last
    return windows[:, :, :, offset:offset + count].permute(0, 1, 3, 2, 4)


def candidate_mask(first: int, count: int, width: int, device, dtype) -> torch.Tensor:
    """D×W mask, 1 where the candidate x − d falls inside the right image."""
    x = torch.arange(width, device=device)
    d = torch.arange(first, first + count, device=device)
    xr = x[None, :] - d[:, None]
    return ((xr >= 0) & (xr < width)).to(dtype)


def _groupwise_reversed(left, right, first, count, groups):
    b, c, h, w = left.shape
    prod = left.unsqueeze(2) * _shifted_right_reversed(right, first, count)  # the one B×C×D×H×W temporary
    return prod.view(b, groups, c // groups, count, h, w).mean(2)


def _concat_reversed(left, right, first, count):
    mask = candidate_mask(first, count, left.shape[-1], left.device, left.dtype).flip(0)
    left_part = left.unsqueeze(2) * mask[None, None, :, None, :]
    return torch.cat((left_part, _shifted_right_reversed(right, first, count)), 1)


def groupwise_volume(left: torch.Tensor, right: torch.Tensor, first: int, count: int, groups: int) -> torch.Tensor:
    """Group-wise correlation B×G×D×H×W over integer candidates ``first … first+count-1`` (mean over
    each group's channels, 0 where the match is outside the right image)."""
    return _groupwise_reversed(left, right, first, count, groups).flip(2)


def concat_volume(left: torch.Tensor, right: torch.Tensor, first: int, count: int) -> torch.Tensor:
    """Concatenation volume B×2C×D×H×W; both halves are 0 where the match is outside the right image."""
    return _concat_reversed(left, right, first, count).flip(2)


def fused_volume(left: dict, right: dict, level: int, first: int, count: int, groups: int) -> torch.Tensor:
    """[group-wise correlation, concat] volume of feature level ``level`` (level k is at 1/2^(k−1)).
    Without autograd it is gathered row by row like the cascade volume (no B×C×D×H×W product
    temporary, written channels-last)."""
    gl = left[f"gw{level}"]
    if not torch.is_grad_enabled() and gl.device.type == "cpu":
        b, _, h, w = gl.shape
        grid = torch.arange(first, first + count, device=gl.device).view(1, count, 1, 1)  # whole candidates
        return _gathered_volume(left, right, level, grid.expand(b, count, h, w), groups, mask_left=True,
                                append_samples=False)
    gwc = _groupwise_reversed(left[f"gw{level}"], right[f"gw{level}"], first, count, groups)
    cat = _concat_reversed(left[f"concat{level}"], right[f"concat{level}"], first, count)
    return torch.cat((gwc, cat), 1).flip(2)


def warp_right(right: torch.Tensor, samples: torch.Tensor, bilinear: bool) -> torch.Tensor:
    """Right features at x − samples: B×C×N×H×W for per-pixel samples B×N×H×W, zero outside the image.

    Nearest sampling of integer samples equals the authors' integer gather; bilinear sampling keeps
    fractional samples and passes gradients to them.
    """
    b, c, h, w = right.shape
    n = samples.shape[1]
    xs = torch.arange(w, device=right.device, dtype=right.dtype).view(1, 1, 1, w)
    ys = torch.arange(h, device=right.device, dtype=right.dtype).view(1, 1, h, 1)
    gx = (xs - samples) * (2.0 / max(w - 1, 1)) - 1.0
    gy = (ys * (2.0 / max(h - 1, 1)) - 1.0).expand_as(gx)
    grid = torch.stack((gx, gy), -1).view(b, n * h, w, 2)
    warped = F.grid_sample(right, grid, mode="bilinear" if bilinear else "nearest", padding_mode="zeros",
                           align_corners=True)
    return warped.view(b, c, n, h, w)


def cascade_volume(left: dict, right: dict, level: int, samples: torch.Tensor, groups: int,
                   bilinear: bool) -> torch.Tensor:
    """[group-wise correlation, concat(left, warped right), sample values] over per-pixel samples."""
    if (not bilinear and not torch.is_grad_enabled() and samples.device.type == "cpu"
            and bool((samples == samples.round()).all())):  # whole-pixel samples (the authors' integer cascade)
        return _gathered_volume(left, right, level, samples, groups, mask_left=False, append_samples=True)
    gl, gr = left[f"gw{level}"], right[f"gw{level}"]
    b, c, h, w = gl.shape
    n = samples.shape[1]
    warped = warp_right(gr, samples, bilinear)
    if warped.requires_grad:
        warped = warped * gl.unsqueeze(2)
    else:  # inference: reuse the warped buffer
        warped.mul_(gl.unsqueeze(2))
    gwc = warped.view(b, groups, c // groups, n, h, w).mean(2)
    cl, cr = left[f"concat{level}"], right[f"concat{level}"]
    cat_left = cl.unsqueeze(2).expand(-1, -1, n, -1, -1)
    return torch.cat((gwc, cat_left, warp_right(cr, samples, bilinear), samples.unsqueeze(1)), 1)


def _pixel_rows(features: torch.Tensor) -> torch.Tensor:
    """B×C×H×W → (B·H·W + 1)×C: one row of channels per pixel, then a row of zeros."""
    b, c, h, w = features.shape
    rows = features.new_empty(b * h * w + 1, c)
    rows[:-1].view(b, h, w, c).copy_(features.permute(0, 2, 3, 1))
    rows[-1].zero_()
    return rows


def _group_mean_matrix(channels: int, groups: int, like: torch.Tensor) -> torch.Tensor:
    """C×G matrix averaging each group's consecutive channels (row c has 1/(C/G) in column c // (C/G))."""
    if channels % groups:
        raise ValueError(f"group-wise correlation: {channels} channels do not split into {groups} groups")
    per = channels // groups
    owner = torch.arange(channels, device=like.device) // per
    return (owner[:, None] == torch.arange(groups, device=like.device)[None, :]).to(like.dtype) / per


_CHUNK_BYTES = 1 << 19  # bytes of gathered rows per thread and pass: the gather, product and group mean stay in L2


def _gathered_volume(left: dict, right: dict, level: int, samples: torch.Tensor, groups: int, *, mask_left: bool,
                     append_samples: bool) -> torch.Tensor:
    """The cost volumes of whole-pixel candidates without autograd, equal to the definitions within float
    noise (another summation order in the group mean): [group-wise correlation, left concat features
    (zero where x − s leaves the image when ``mask_left``, as the fused volume), right concat features
    at x − s, then s itself when ``append_samples`` (the cascade volume)].

    Each right pixel x − s is a row gathered from a pixels × channels table (``index_select``, a row
    copy; out-of-image samples read a zero row) instead of a grid sample or a shifted 5-D product, and
    the volume is written channels-last (B×N×H×W×C in memory), the layout the 3D convs take, so no
    concatenation or layout copy follows. The group-wise part runs over cache-sized runs of pixels:
    gather, product with the left features, group mean as a product with a C×G averaging matrix (a
    reduction over 4–8 innermost elements is slow), written into the volume: 1.5–1.7× faster than
    the grid-sampled cascade volume (``benchmarks/bench_parts.py``)."""
    gl, gr = left[f"gw{level}"], right[f"gw{level}"]
    cl, cr = left[f"concat{level}"], right[f"concat{level}"]
    b, c, h, w = gl.shape
    n, cc, hw = samples.shape[1], cl.shape[1], h * w
    xs = torch.arange(w, device=samples.device).view(1, 1, 1, w)
    src = xs - samples.to(torch.long)
    inside = (src >= 0) & (src < w)
    pixel = (torch.arange(b * h, device=samples.device) * w).view(b, 1, h, 1) + src
    index = torch.where(inside, pixel, b * hw).contiguous()  # B×N×H×W rows; the zero row outside
    out = gl.new_empty(b, n, h, w, groups + 2 * cc + int(append_samples))
    flat_out = out.view(b, n, hw, -1)
    right_rows, left_rows = _pixel_rows(gr), gl.permute(0, 2, 3, 1).reshape(b, hw, c)
    mean = _group_mean_matrix(c, groups, gl)
    run = min(hw, max(1, _CHUNK_BYTES * max(1, torch.get_num_threads()) // (gl.element_size() * c)))
    buffer, grouped = gl.new_empty(run, c), gl.new_empty(run, groups)
    for i in range(b):
        for k in range(n):
            plane = index[i, k].view(-1)
            for start in range(0, hw, run):
                stop = min(start + run, hw)
                part = torch.index_select(right_rows, 0, plane[start:stop], out=buffer[:stop - start])
                part.mul_(left_rows[i, start:stop])
                torch.mm(part, mean, out=grouped[:stop - start])
                flat_out[i, k, start:stop, :groups] = grouped[:stop - start]
    left_concat = cl.permute(0, 2, 3, 1).unsqueeze(1)
    if mask_left:
        torch.mul(left_concat, inside.unsqueeze(-1), out=out[..., groups:groups + cc])
    else:
        out[..., groups:groups + cc] = left_concat
    out[..., groups + cc:groups + 2 * cc] = torch.index_select(_pixel_rows(cr), 0, index.view(-1)).view(b, n, h, w, cc)
    if append_samples:
        out[..., -1] = samples
    return out.permute(0, 4, 1, 2, 3)


def regress_grid(logits: torch.Tensor, first: int):
    """Soft-argmax over the candidate grid ``first + k``: (probabilities, disparity B×1×H×W)."""
    prob = F.softmax(logits, dim=1)
    values = torch.arange(first, first + logits.shape[1], device=logits.device, dtype=logits.dtype)
    disp = (prob * values.view(1, -1, 1, 1)).sum(1, keepdim=True)
    return prob, disp, values.view(1, -1, 1, 1)


def regress_full_resolution(logits: torch.Tensor, first: int, scale: int, size: tuple[int, int]) -> torch.Tensor:
    """Training regression of a grid cost B×1×D×h×w at 1/``scale``: the cost is upsampled trilinearly
    (align_corners) to D·scale candidates × ``size`` before the softmax, and the candidates are the
    full-resolution values ``first·scale + k``; returns B×1×H×W in full-resolution px."""
    count = logits.shape[2] * scale
    up = F.interpolate(logits, (count, *size), mode="trilinear", align_corners=True).squeeze(1)
    prob = F.softmax(up, dim=1)
    values = torch.arange(first * scale, first * scale + count, device=up.device, dtype=up.dtype)
    return (prob * values.view(1, -1, 1, 1)).sum(1, keepdim=True)


def upsample_disparity(disp: torch.Tensor, scale: int, size: tuple[int, int]) -> torch.Tensor:
    """A 1/``scale`` map (stage px) → ``size``, full-resolution px (bilinear, align_corners)."""
    return F.interpolate(disp * scale, size, mode="bilinear", align_corners=True)


def regress_samples(logits: torch.Tensor, samples: torch.Tensor):
    prob = F.softmax(logits, dim=1)
    return prob, (prob * samples).sum(1, keepdim=True)


def spread(prob: torch.Tensor, values: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Standard deviation of the candidate distribution around ``centre`` (the uncertainty σ)."""
    variance = (prob * (values - centre) ** 2).sum(1, keepdim=True)
    return variance.clamp_min(1e-12).sqrt()  # clamp: finite gradient where the distribution is a peak


def search_range(lower: torch.Tensor, upper: torch.Tensor, min_width: float, lo: float, hi: float):
    """Widen [lower, upper] symmetrically to at least ``min_width`` and clamp it to [lo, hi]
    (operations in the authors' order, so that the later floor / ceil round alike)."""
    deficit = torch.clamp(min_width - upper + lower, min=0) / 2.0
    return torch.clamp(lower - deficit, min=lo, max=hi), torch.clamp(upper + deficit, min=lo, max=hi)


def uniform_samples(lower: torch.Tensor, upper: torch.Tensor, inner: int, integer: bool) -> torch.Tensor:
    """``inner`` evenly spaced samples strictly inside [lower, upper] plus both ends: B×(inner+2)×H×W.

    ``integer`` reproduces the authors' whole-pixel samples: ``floor`` of the lower end, ``ceil`` of
    the upper end, and the inner samples rounded down (their cast truncates, which is the same on their
    non-negative ranges). It also cuts the gradient to the range parameters, as theirs does.
    """
    steps = torch.arange(1, inner + 1, device=lower.device, dtype=lower.dtype).view(1, -1, 1, 1)
    inside = lower + (upper - lower) / (inner + 1) * steps
    if not integer:
        return torch.cat((lower, inside, upper), 1)
    return torch.cat((lower.floor(), inside.floor(), upper.ceil()), 1).detach()
