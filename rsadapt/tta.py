"""Test-time steps for any rsadapt model: vertical-flip averaging and the left-right check with hole
filling. Both keep the sign convention (a vertical flip keeps epipolar rows and columns)."""
from __future__ import annotations

import numpy as np
import torch

from .classic import fill_holes, lr_check
from .errors import RsadaptError

STEPS = ("valign", "vflip", "lrfill")


def parse_steps(text: str | None) -> tuple[str, ...]:
    if not text:
        return ()
    steps = tuple(s.strip().lower() for s in text.split(",") if s.strip())
    bad = [s for s in steps if s not in STEPS]
    if bad:
        raise RsadaptError(f"--tta: unknown step(s) {', '.join(bad)} (known: {', '.join(STEPS)})")
    return steps


@torch.inference_mode()
def _left(model, left: torch.Tensor, right: torch.Tensor, vflip: bool) -> torch.Tensor:
    d = model(left, right).disparity
    if vflip:
        d2 = model(torch.flip(left, (-2,)), torch.flip(right, (-2,))).disparity
        d = 0.5 * (d + torch.flip(d2, (-2,)))
    return d


@torch.inference_mode()
def _right(model, left: torch.Tensor, right: torch.Tensor, vflip: bool) -> torch.Tensor:
    d = model.predict_right(left, right).disparity
    if vflip:
        d2 = model.predict_right(torch.flip(left, (-2,)), torch.flip(right, (-2,))).disparity
        d = 0.5 * (d + torch.flip(d2, (-2,)))
    return d


def align_right(model, left: torch.Tensor, right: torch.Tensor, bit_depth: int | None = 8,
                min_shift: float = 0.25) -> tuple[torch.Tensor, list[float]]:
    """Label-free correction of a residual vertical parallax: predict, find the vertical shift of the
    right view that best matches the left under that prediction (census), move the right view back.
    Returns the corrected right views and the shifts found (rows, right content lower when > 0)."""
    from .classic import estimate_vertical_offset
    from .data.realtex import vertical_shift

    with torch.inference_mode():
        d0 = model(left, right).disparity
    out, shifts = [], []
    for i in range(left.shape[0]):
        l = left[i].cpu().numpy().transpose(1, 2, 0)
        r = right[i].cpu().numpy().transpose(1, 2, 0)
        dy = estimate_vertical_offset(l, r, d0[i, 0].cpu().numpy(), bit_depth=bit_depth)
        shifts.append(dy)
        if abs(dy) >= min_shift:
            r = vertical_shift(np.ascontiguousarray(r), -dy)
        out.append(torch.from_numpy(np.ascontiguousarray(r.transpose(2, 0, 1))))
    return torch.stack(out).to(right.device, right.dtype), shifts


def predict_with_tta(model, left: torch.Tensor, right: torch.Tensor, steps=(), bit_depth: int | None = 8) -> torch.Tensor:
    """B×1×H×W left disparity of ``model`` with the given steps ("valign", "vflip", "lrfill"); ``bit_depth``
    scales the images for valign's census (``None``: each image's own range, for inputs already normalised)."""
    steps = tuple(steps)
    if "valign" in steps:
        right, _ = align_right(model, left, right, bit_depth)
    vflip = "vflip" in steps
    d_left = _left(model, left, right, vflip)
    if "lrfill" not in steps:
        return d_left
    if not hasattr(model, "predict_right"):
        raise RsadaptError("lrfill needs a model with predict_right (an rsadapt adapter model)")
    d_right = _right(model, left, right, vflip)
    out = []
    for dl, dr in zip(d_left[:, 0].cpu().numpy(), d_right[:, 0].cpu().numpy()):
        ok = lr_check(dl, dr, threshold=1.0)
        out.append(fill_holes(dl, ok, median=3) if ok.mean() > 0.2 else dl)
    return torch.from_numpy(np.stack(out))[:, None].to(d_left.device)
