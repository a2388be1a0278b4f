"""Argument checks every layer shares: disparity ranges, band counts, stereo-pair tensors.

A leaf module (it imports only :mod:`rsadapt.errors`): the builder, the adapter, the zoo and the
plugins call these, so a bad value gets the same one-line message wherever it enters.
"""
from __future__ import annotations

import math
from typing import Any

from .errors import RsadaptError


def check_disp_range(disp_range: Any, where: str = "disp_range") -> tuple[int, int]:
    """``(dmin, dmax)`` of whole pixels with dmin < dmax (half-open ``[dmin, dmax)``), as ints."""
    try:
        dmin, dmax = disp_range
        dmin_f, dmax_f = float(dmin), float(dmax)
    except (TypeError, ValueError):
        raise RsadaptError(f"{where} must be (dmin, dmax), got {disp_range!r}") from None
    if not (dmin_f.is_integer() and dmax_f.is_integer()):
        raise RsadaptError(f"{where} bounds must be whole pixels, got {disp_range!r}")
    if dmin_f >= dmax_f:
        raise RsadaptError(f"{where} must have dmin < dmax (half-open [dmin, dmax)), got {disp_range!r}")
    return int(dmin_f), int(dmax_f)


def round_disp_range(disp_range: Any, multiple: int, where: str = "disp_range") -> tuple[int, int]:
    """A finite ``(dmin, dmax)`` with dmin < dmax, rounded outward to multiples of ``multiple``."""
    try:
        dmin, dmax = (float(v) for v in disp_range)
    except (TypeError, ValueError):
        raise RsadaptError(f"{where} must be (dmin, dmax), got {disp_range!r}") from None
    if not (math.isfinite(dmin) and math.isfinite(dmax)) or dmin >= dmax:
        raise RsadaptError(f"{where} must have finite dmin < dmax (half-open), got {disp_range!r}")
    return multiple * math.floor(dmin / multiple), multiple * math.ceil(dmax / multiple)


def check_in_chans(in_chans: Any, where: str = "in_chans") -> int:
    """A positive integer band count (``True`` is not a band count)."""
    if not isinstance(in_chans, int) or isinstance(in_chans, bool) or in_chans < 1:
        raise RsadaptError(f"{where} must be a positive integer, got {in_chans!r}")
    return in_chans


def check_stereo_pair(left, right, in_chans: int | None = None, where: str = "") -> tuple[int, int]:
    """Two B×C×H×W tensors of one shape (with ``in_chans`` bands when given); returns (H, W)."""
    prefix = f"{where}: " if where else ""
    if left.dim() != 4 or right.shape != left.shape:
        raise RsadaptError(f"{prefix}left and right must be B×C×H×W of one shape, got {tuple(left.shape)} and "
                           f"{tuple(right.shape)}")
    if in_chans is not None and left.shape[1] != in_chans:
        raise RsadaptError(f"{prefix}built for in_chans={in_chans}, got {left.shape[1]} bands")
    return int(left.shape[-2]), int(left.shape[-1])


def check_tensor_inputs(module, args, kwargs=None, *, strict: bool = False) -> None:
    """Forward pre-hook of every network rsadapt builds: numpy images (any non-tensor with ``strict``, as
    the adapted model checks its two images) get a one-line error pointing to ``rsadapt.predict`` instead
    of an AttributeError deep inside the network."""
    import numpy as np
    import torch

    values = list(args) + list((kwargs or {}).values())
    for value in values[:2]:
        if isinstance(value, np.ndarray) or (strict and not isinstance(value, torch.Tensor)):
            kind = f"{type(value).__module__}.{type(value).__name__}".removeprefix("builtins.")
            raise RsadaptError(f"{type(module).__name__} takes torch tensors B×C×H×W, got {kind}; for numpy "
                               f"images (H×W or H×W×C) use rsadapt.predict(model, left, right)")


def check_network_inputs(module, args, kwargs=None) -> None:
    """Forward pre-hook of every network the registry builds: tensors (not numpy), B×C×H×W of one shape,
    the band count the network was built for — checked once here, before any plugin code runs."""
    check_tensor_inputs(module, args, kwargs)
    values = (list(args) + list((kwargs or {}).values()))[:2]
    if len(values) == 2 and all(hasattr(v, "dim") for v in values):
        in_chans = getattr(module, "in_chans", None)
        check_stereo_pair(values[0], values[1], in_chans if isinstance(in_chans, int) else None,
                          where=getattr(module, "arch_name", "") or type(module).__name__)
