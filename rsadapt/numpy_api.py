"""``rsadapt.predict(model, left, right)``: the disparity of a pair of numpy images, in one call.

The model is a zoo tag (``arch.tag``), ``local-dir:DIR`` / a model folder, or an adapted model object
(``rsadapt.create_model("arch.tag", pretrained=True)``, ``rsadapt.adapt(...)``). Images are H×W or H×W×C
numpy arrays of raw band values (any integer, bool or float dtype; channels last), as read from the
files: the model's card normalises them. Pairs small enough run whole; larger ones are tiled with the
feathered blending of ``rsadapt predict`` (``tile`` / ``overlap``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .errors import RsadaptError

DEFAULT_MAX_WHOLE_PIXELS = 1024 * 1024


def _image(array: Any, what: str) -> np.ndarray:
    """``array`` as a float32 H×W×C array, or a one-line error naming what is wrong with it."""
    if isinstance(array, (str, Path)):
        raise RsadaptError(f"rsadapt.predict: {what} is a path ({str(array)!r}); pass a numpy array (read the file "
                           f"first) or run `rsadapt predict --left L --right R --out D.tif` on files")
    if not isinstance(array, np.ndarray):
        kind = f"{type(array).__module__}.{type(array).__name__}".removeprefix("builtins.")
        hint = " (call .cpu().numpy() and put the bands last, or call the model on B×C×H×W tensors)" \
            if type(array).__module__.startswith("torch") else ""
        raise RsadaptError(f"rsadapt.predict: {what} must be a numpy array H×W or H×W×C, got {kind}{hint}")
    if array.ndim not in (2, 3):
        raise RsadaptError(f"rsadapt.predict: {what} must be H×W or H×W×C (bands last), got shape {array.shape}")
    if array.dtype.kind not in "biuf":
        raise RsadaptError(f"rsadapt.predict: {what} has dtype {array.dtype}; images are bool, integer or float")
    if array.shape[0] < 1 or array.shape[1] < 1 or (array.ndim == 3 and array.shape[2] < 1):
        raise RsadaptError(f"rsadapt.predict: {what} is empty (shape {array.shape})")
    image = array[..., None] if array.ndim == 2 else array
    return np.ascontiguousarray(image, dtype=np.float32)


def _model(model: Any, device):
    from torch import nn

    from .adapter.model import SatelliteModel

    if isinstance(model, (str, Path)):
        name = str(model)
        from .plugins import get_host

        if name in get_host().models:
            raise RsadaptError(f"rsadapt.predict: {name!r} is an architecture without weights; name a zoo tag "
                               f"such as '{name}.<tag>' (see `rsadapt zoo list`), a model folder, or pass "
                               f"rsadapt.adapt({name!r}, ...)")
        from .evaluate.model_arg import resolve_model

        return resolve_model(name, device=device)
    if isinstance(model, SatelliteModel):
        return model
    if isinstance(model, nn.Module):
        raise RsadaptError(f"rsadapt.predict: {type(model).__name__} is a bare network (normalised inputs, its "
                           f"own range); wrap it with rsadapt.adapt(network, disp_range=..., normalization=...) "
                           f"or pass a zoo tag")
    raise RsadaptError(f"rsadapt.predict: model must be a zoo tag, a model folder or an adapted model, got "
                       f"{type(model).__name__} {model!r:.60}")


def predict(model, left, right, *, tta=None, tile: int | None = None, overlap: int | None = None,
            nodata: float | None = None, device=None, max_whole_pixels: int = DEFAULT_MAX_WHOLE_PIXELS) -> np.ndarray:
    """H×W float32 left-view disparity of one pair (sign convention: left x is at x − d on the right).

    - ``model``: zoo tag, ``local-dir:DIR`` / model folder, or an adapted model (left in its train/eval
      state as given).
    - ``left``, ``right``: H×W or H×W×C numpy arrays of one shape, raw band values, any real dtype; the
      band count must be the model's.
    - ``tta``: ``None`` or test-time steps, ``"valign,vflip,lrfill"`` or a list of them (pairs that run
      whole only).
    - ``tile`` / ``overlap``: tiling of pairs above ``max_whole_pixels`` (defaults 1024 / 128 px).
    - ``nodata``: input value marking missing pixels (besides all-zero and NaN / Inf ones).

    Pixels where the left image holds no data are NaN.
    """
    import torch

    from .evaluate.core import Evaluator
    from .evaluate.model_arg import check_device
    from .predict import check_tiling, data_mask
    from .tta import parse_steps

    if tta is None:
        steps: tuple[str, ...] = ()
    elif isinstance(tta, str) or (isinstance(tta, (list, tuple)) and all(isinstance(s, str) for s in tta)):
        try:
            steps = parse_steps(tta if isinstance(tta, str) else ",".join(tta))
        except RsadaptError as exc:
            raise RsadaptError(f"rsadapt.predict: tta={tta!r}: {str(exc).removeprefix('--tta: ')}") from None
    else:
        raise RsadaptError(f"rsadapt.predict: tta must be None, a comma list or a list of step names, got {tta!r}")
    if nodata is not None:
        try:
            nodata = float(nodata)
        except (TypeError, ValueError):
            raise RsadaptError(f"rsadapt.predict: nodata must be a number, got {nodata!r}") from None
    if tile is not None or overlap is not None:
        from .predict import DEFAULT_OVERLAP, DEFAULT_TILE

        try:
            check_tiling(DEFAULT_TILE if tile is None else tile, DEFAULT_OVERLAP if overlap is None else overlap)
        except RsadaptError as exc:
            raise RsadaptError(f"rsadapt.predict: tile={tile!r}, overlap={overlap!r}: {exc}") from None
    dev = check_device(device)
    l_img, r_img = _image(left, "left"), _image(right, "right")
    if l_img.shape != r_img.shape:
        raise RsadaptError(f"rsadapt.predict: left and right differ in shape: {np.shape(left)} vs {np.shape(right)}")
    net = _model(model, dev)
    bands = l_img.shape[2]
    if bands != net.in_chans:
        raise RsadaptError(f"rsadapt.predict: the model takes {net.in_chans} band(s), the images have {bands} "
                           f"(shape {np.shape(left)}; bands go last: H×W×C)")
    card = getattr(net, "card", None)
    bit_depth = getattr(card, "bit_depth", None) or _bit_depth_of(np.asarray(left))
    was_training = net.training
    try:
        evaluator = Evaluator(net, device=dev, max_whole_pixels=max_whole_pixels, tile=tile, overlap=overlap,
                              progress=False, tta=steps)
        lt = torch.from_numpy(l_img.transpose(2, 0, 1).copy())
        rt = torch.from_numpy(r_img.transpose(2, 0, 1).copy())
        disp = np.asarray(evaluator.predict(lt, rt, nodata=nodata, bit_depth=bit_depth), dtype=np.float32)
    finally:
        net.train(was_training)
    disp = disp.copy() if not disp.flags.writeable else disp
    disp[~data_mask(l_img, nodata)] = np.nan
    return disp


def _bit_depth_of(array: np.ndarray) -> int:
    if array.dtype == np.uint8 or array.dtype == np.bool_:
        return 8
    top = float(np.nanmax(array)) if array.size else 0.0
    return 8 if top <= 255 else 11 if top <= 2047 else 12 if top <= 4095 else 16


__all__ = ["predict"]
