"""``rsadapt.predict(model, left, right)``: the disparity of a pair of numpy images, in one call.

The model is a zoo tag (``arch.tag``), ``local-dir:DIR`` / a model folder, or an adapted model object
(``rsadapt.create_model("arch.tag", pretrained=True)``, ``rsadapt.adapt(...)``). Images are H×W or H×W×C
numpy arrays of raw band values (any integer, bool or float dtype; channels last), as read from the
files: the model's card normalises them. Pairs small enough run whole; larger ones are tiled with the
feathered blending of ``rsadapt predict`` (``tile`` / ``overlap``).
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import RsadaptError
from .confidence import DEFAULT_LR_THRESHOLD, lr_products
from .geometry import DEFAULT_TILE, auto_overlap_note, check_tiling, model_divisor, one_tile
from .tiling import TiledPredictor, check_cost_volume, data_mask, infer_views

DEFAULT_MAX_WHOLE_PIXELS = 1024 * 1024


class Prediction(NamedTuple):
    """What ``rsadapt.predict(..., confidence=True)`` returns: H×W float32 ``disparity`` (NaN where the left
    image holds no data), float32 ``confidence`` in [0, 1] and the uint8 ``validity`` bitmask
    (:mod:`rsadapt.predict.confidence`)."""

    disparity: np.ndarray
    confidence: np.ndarray
    validity: np.ndarray


def _image(array: Any, what: str) -> tuple[np.ndarray, float | None]:
    """``array`` (or the image file it names) as a float32 H×W×C array and the file's nodata, or a
    one-line error naming what is wrong with it."""
    file_nodata = None
    if isinstance(array, (str, Path)):
        from ..io import image_info, read_image

        path = Path(array)
        if not path.is_file():
            raise RsadaptError(f"rsadapt.predict: {what} image {str(array)!r} is not a file "
                               f"({'a folder' if path.is_dir() else 'no such file'})")
        file_nodata = image_info(path).nodata
        array = read_image(path)
    if not isinstance(array, np.ndarray):
        kind = f"{type(array).__module__}.{type(array).__name__}".removeprefix("builtins.")
        hint = " (call .cpu().numpy() and put the bands last, or call the model on B×C×H×W tensors)" \
            if type(array).__module__.startswith("torch") else ""
        raise RsadaptError(f"rsadapt.predict: {what} must be a numpy array H×W or H×W×C, got {kind}{hint} "
                           f"(or the path of an image file)")
    if array.ndim not in (2, 3):
        raise RsadaptError(f"rsadapt.predict: {what} must be H×W or H×W×C (bands last), got shape {array.shape}")
    if array.dtype.kind not in "biuf":
        raise RsadaptError(f"rsadapt.predict: {what} has dtype {array.dtype}; images are bool, integer or float")
    if array.shape[0] < 1 or array.shape[1] < 1 or (array.ndim == 3 and array.shape[2] < 1):
        raise RsadaptError(f"rsadapt.predict: {what} is empty (shape {array.shape})")
    image = array[..., None] if array.ndim == 2 else array
    return np.ascontiguousarray(image, dtype=np.float32), file_nodata


def _model(model: Any, device):
    from ..resolver import resolve_model

    return resolve_model(model, device=device, api="rsadapt.predict")


def _steps(tta) -> tuple[str, ...]:
    from ..tta import parse_steps

    if tta is None:
        return ()
    if isinstance(tta, str) or (isinstance(tta, (list, tuple)) and all(isinstance(s, str) for s in tta)):
        try:
            return parse_steps(tta if isinstance(tta, str) else ",".join(tta))
        except RsadaptError as exc:
            raise RsadaptError(f"rsadapt.predict: tta={tta!r}: {str(exc).removeprefix('--tta: ')}") from None
    raise RsadaptError(f"rsadapt.predict: tta must be None, a comma list or a list of step names, got {tta!r}")


def _zero_nodata(image: np.ndarray, nodata: float | None) -> np.ndarray:
    """A float32 copy of an H×W×C image with its nodata pixels (a NaN / Inf band, or every band equal to
    ``nodata``) set to 0 in all bands, as black-border pixels: no statistic of the normalisation sees them."""
    keep = np.all(np.isfinite(image), axis=-1, keepdims=True)
    if nodata is not None and math.isfinite(float(nodata)) and float(nodata) != 0.0:
        keep &= ~np.all(image == nodata, axis=-1, keepdims=True)
    return np.where(keep, image, 0).astype(np.float32)


def predict_views(net, left: np.ndarray, right: np.ndarray, *, device, steps=(), want_lr: bool = False,
                  nodata: float | None = None, tile: int | None = None, overlap: int | None = None,
                  max_whole_pixels: int = DEFAULT_MAX_WHOLE_PIXELS, bit_depth: int = 8,
                  right_nodata: float | None | type(Ellipsis) = ...) -> dict[str, np.ndarray]:
    """``{"left", ["right", "confidence"]}`` H×W float32 maps of an H×W×C float32 pair (NaN / Inf pixels
    and those equal to ``nodata`` — ``right_nodata`` for the right view when it is given — zeroed: they are
    nodata); whole when small enough, else tiled (test-time steps then run per tile)."""
    import torch

    h, w = left.shape[:2]
    left = _zero_nodata(left, nodata)
    right = _zero_nodata(right, nodata if right_nodata is ... else right_nodata)
    if h * w > max_whole_pixels:
        tile = tile or DEFAULT_TILE
        if overlap is None or overlap == "auto":
            overlap = _auto_overlap(net, tile, h, w)
        tiler = TiledPredictor(net, tile=tile, overlap=overlap, device=device, progress=False, tta=steps)
        return tiler.predict_views(left, right, want_right=want_lr, want_confidence=want_lr, nodata=nodata)
    check_cost_volume(net, h, w, device, what="image")
    lt = torch.from_numpy(left.transpose(2, 0, 1).copy())[None].to(device)
    rt = torch.from_numpy(right.transpose(2, 0, 1).copy())[None].to(device)
    return infer_views(net, lt, rt, steps=steps, bit_depth=bit_depth, want_right=want_lr, want_confidence=want_lr)


def _auto_overlap(net, tile: int, h: int, w: int) -> int:
    """The default overlap of a tiled pair: measured on the model (``--overlap auto``), 0 for one tile."""
    if one_tile(h, w, tile, model_divisor(net)):
        return 0
    overlap, note = auto_overlap_note(net, tile)
    if note:
        warnings.warn(f"rsadapt.predict: {note}; tiles overlap by {overlap} px", RuntimeWarning, stacklevel=4)
    return overlap


def _check_views_hold_data(l_img, r_img, l_nodata, r_nodata) -> None:
    """Warn (one line per view) about NaN / Inf pixels, which are nodata; refuse a right view without any data:
    no left pixel could be matched, and the network would return a full map of made-up disparities."""
    counts = {}
    for what, img in (("left", l_img), ("right", r_img)):
        counts[what] = int(np.count_nonzero(~np.all(np.isfinite(img), axis=-1)))
    total = r_img.shape[0] * r_img.shape[1]
    if not data_mask(r_img, r_nodata).any():
        if counts["right"] == total:
            why = "every pixel has a NaN / Inf band"
        else:
            why = "every pixel is nodata (all bands 0" + (f" or {r_nodata:g}" if r_nodata is not None else "") \
                + ", or a NaN / Inf band)"
        raise RsadaptError(f"rsadapt.predict: right ({r_img.shape[0]}x{r_img.shape[1]}) holds no data: {why}; "
                           f"there is nothing to match the left view against")
    for what, bad in counts.items():
        if bad:
            warnings.warn(f"rsadapt.predict: {what}: {bad} NaN/Inf pixel(s) of {total} treated as nodata",
                          RuntimeWarning, stacklevel=3)


def predict(model, left, right, *, tta=None, tile: int | None = None, overlap: int | str | None = None,
            nodata: float | None = None, device=None, max_whole_pixels: int = DEFAULT_MAX_WHOLE_PIXELS,
            confidence: bool = False, lr_threshold: float = DEFAULT_LR_THRESHOLD):
    """H×W float32 left-view disparity of one pair (sign convention: left x is at x − d on the right).

    - ``model``: zoo tag, ``local-dir:DIR`` / model folder, or an adapted model (left in its train/eval
      state as given).
    - ``left``, ``right``: H×W or H×W×C numpy arrays of one shape, raw band values, any real dtype, or
      paths of image files (their nodata tag is used); the band count must be the model's.
    - ``tta``: ``None`` or test-time steps, ``"valign,vflip,lrfill"`` or a list of them (per tile on tiled
      pairs: valign then finds each tile's own vertical offset).
    - ``tile`` / ``overlap``: tiling of pairs above ``max_whole_pixels`` (tile default 1024 px; overlap in
      px, default ``"auto"``: measured on the model as ``rsadapt predict --overlap auto``, with a warning when
      the model cannot be tiled exactly; 0 is allowed, and right where one tile covers the pair).
    - ``nodata``: input value marking missing pixels (besides all-zero and NaN / Inf ones; NaN / Inf pixels
      are counted in a RuntimeWarning). A right view without any data is refused.
    - ``confidence``: also the confidence map and the validity bitmask of the left-right check (the right
      view is predicted for it): returns a :class:`Prediction` ``(disparity, confidence, validity)``.

    Pixels where the left image holds no data are NaN.
    """
    from ..resolver import check_device

    steps = _steps(tta)
    if nodata is not None:
        try:
            nodata = float(nodata)
        except (TypeError, ValueError):
            raise RsadaptError(f"rsadapt.predict: nodata must be a number, got {nodata!r}") from None
    if tile is not None or (overlap is not None and overlap != "auto"):
        try:
            check_tiling(DEFAULT_TILE if tile is None else tile, 0 if overlap in (None, "auto") else overlap)
        except RsadaptError as exc:
            raise RsadaptError(f"rsadapt.predict: tile={tile!r}, overlap={overlap!r}: {exc}") from None
    if not isinstance(confidence, bool):
        raise RsadaptError(f"rsadapt.predict: confidence must be True or False, got {confidence!r}")
    dev = check_device(device)
    (l_img, l_nodata), (r_img, r_nodata) = _image(left, "left"), _image(right, "right")
    if l_img.shape != r_img.shape:
        raise RsadaptError(f"rsadapt.predict: left and right differ in shape: {_shape(left, l_img)} vs "
                           f"{_shape(right, r_img)}")
    l_nodata = nodata if nodata is not None else l_nodata
    r_nodata = nodata if nodata is not None else r_nodata
    _check_views_hold_data(l_img, r_img, l_nodata, r_nodata)
    net = _model(model, dev)
    bands = l_img.shape[2]
    if bands != net.in_chans:
        raise RsadaptError(f"rsadapt.predict: the model takes {net.in_chans} band(s), the images have {bands} "
                           f"(shape {_shape(left, l_img)}; "
                           f"bands go last: H×W×C)")
    card = getattr(net, "card", None)
    bit_depth = getattr(card, "bit_depth", None) or _bit_depth_of(l_img)
    import torch

    device = dev if dev is not None else next((p.device for p in net.parameters()), torch.device("cpu"))
    was_training = net.training
    net.eval().to(device)
    try:
        views = predict_views(net, l_img, r_img, device=device, steps=steps, want_lr=confidence, nodata=l_nodata,
                              tile=tile, overlap=overlap, max_whole_pixels=max_whole_pixels, bit_depth=bit_depth,
                              right_nodata=r_nodata)
    finally:
        net.train(was_training)
    left_has = data_mask(l_img, l_nodata)
    disp = np.array(views["left"], dtype=np.float32)
    disp[~left_has] = np.nan
    if not confidence:
        return disp
    right_has = data_mask(r_img, r_nodata)
    d_right = np.where(right_has, views["right"], np.nan).astype(np.float32)
    disp_range = tuple(int(v) for v in net.disp_range) if getattr(net, "disp_range", None) is not None else None
    validity, conf = lr_products(disp, d_right, left_has, right_has, disp_range=disp_range,
                                 network_confidence=views.get("confidence"), threshold=lr_threshold)
    return Prediction(disp, conf, validity)


def _shape(given, image: np.ndarray) -> tuple[int, ...]:
    """The shape as the caller gave it (an array's own, a file's H×W×C)."""
    return image.shape if isinstance(given, (str, Path)) else np.shape(given)


def _bit_depth_of(array: np.ndarray) -> int:
    if array.dtype == np.uint8 or array.dtype == np.bool_:
        return 8
    top = float(np.nanmax(array)) if array.size else 0.0
    return 8 if top <= 255 else 11 if top <= 2047 else 12 if top <= 4095 else 16


__all__ = ["predict", "Prediction", "predict_views"]
