"""The rsadapt method's keys in CARS's ``dense_matching`` configuration, their defaults and checks.

CARS hands a dense-matching method the whole ``dense_matching`` block (the application's own keys such
as ``min_epi_tile_size`` or ``used_band`` too) and validates the union of the application's and the
method's schemas, so an unknown key is CARS's own one-line error. Every value of ours is checked here
first: a bad one is one line naming the key and the value (:class:`OptionError`), raised while CARS reads
its configuration, before any tile is resampled. Nothing here loads weights: a model is checked by its card.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from . import METHOD_NAME

# CARS's own tiling bounds for a dense-matching tile are min/max_epi_tile_size; ours must be a real tile.
MIN_TILE_SIZE = 16
MAX_TILE_SIZE = 20000
BAND_MODES = ("replicate", "refit")
PERFORMANCE_MAP_METHODS = ("risk", "intervals")

DEFAULTS: dict[str, Any] = {
    "method": METHOD_NAME,
    # any zoo tag, local-dir:DIR or a model folder (rsadapt.create_model); never downloaded
    "model": "hmsmnet_lite.us3d",
    "device": "cpu",
    # epipolar tile size (px) CARS cuts the pair into: "auto" sizes it by max_ram_per_worker
    "tile_size": "auto",
    # rsadapt test-time steps ("valign,vflip,lrfill") or null
    "tta": None,
    # the CARS bands the network reads, in its band order; null: the application's used_band
    "bands": None,
    # fewer bands than the network takes: "replicate" the band(s) or "refit" the input convs
    "band_mode": "replicate",
    # the images' bit depth for cards with fixed statistics (image-normalised cards ignore it)
    "bit_depth": None,
    # receptive reach of the network (px) added to CARS's margins, "auto": measured on the model
    "margin": "auto",
    # predict the right view too and invalidate left-right inconsistent and occluded pixels
    "lr_check": True,
    # torch threads per CARS worker, "auto": OMP_NUM_THREADS (CARS sets 1)
    "threads": "auto",
    # CARS sets it for output.auxiliary.ambiguity: the ambiguity layer is 1 - rsadapt's confidence
    "generate_ambiguity": False,
    # CARS's risk / interval performance maps need bounds the rsadapt method does not have: declared empty
    "performance_map_method": None,
    # Pandora's confidence filtering; CARS's first-resolution defaults set it: accepted, not used
    "confidence_filtering": {},
    # the record CARS writes back into its used configuration (see RsadaptLoader.get_conf)
    "loader_conf": None,
}


class OptionError(ValueError):
    """A bad value of the rsadapt method's configuration: one line naming the key and the value."""


def _fail(key: str, value: Any, why: str) -> OptionError:
    return OptionError(f"dense_matching.{key}={value!r} (method {METHOD_NAME}): {why}")


@dataclass(frozen=True)
class ModelInfo:
    """What the card of a model says (read without loading its weights)."""

    name: str
    arch: str
    in_chans: int
    disp_range: tuple[int, int]
    normalization: str
    bit_depth: int | None


def model_info(name: str) -> ModelInfo:
    """The card of ``name`` (zoo tag, ``local-dir:DIR`` or folder), or an :class:`OptionError`."""
    if not isinstance(name, str) or not name.strip():
        raise _fail("model", name, "name a zoo tag such as hmsmnet_lite.us3d, local-dir:DIR or a model folder")
    from rsadapt import RsadaptError, zoo
    from rsadapt.card import ModelCard
    from rsadapt.plugins import get_host

    if name in get_host().models:
        raise _fail("model", name, f"{name!r} is an architecture without weights; name a zoo tag such as "
                                   f"'{name}.<tag>' (rsadapt zoo list) or local-dir:DIR")
    try:
        directory = zoo.resolve(name)
        card = ModelCard.load(directory / "card.json")
    except RsadaptError as exc:
        raise _fail("model", name, str(exc)) from None
    return ModelInfo(name=name, arch=card.arch, in_chans=int(card.in_chans),
                     disp_range=(int(card.disp_range[0]), int(card.disp_range[1])),
                     normalization=card.normalization.mode, bit_depth=card.bit_depth)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _tta(value: Any) -> str | None:
    if value is None or value == "" or value == []:
        return None
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        text = ",".join(value)
    elif isinstance(value, str):
        text = value
    else:
        raise _fail("tta", value, "a comma list of rsadapt test-time steps (valign, vflip, lrfill) or null")
    from rsadapt import RsadaptError
    from rsadapt.tta import parse_steps

    try:
        return ",".join(parse_steps(text)) or None
    except RsadaptError as exc:
        raise _fail("tta", value, str(exc).removeprefix("--tta: ")) from None


def _device(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _fail("device", value, "a torch device name: cpu, cuda, cuda:1, mps or auto")
    import torch

    if value == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        torch.device(value)
    except (RuntimeError, ValueError):
        raise _fail("device", value, "not a device name (cpu, cuda, cuda:1, mps or auto)") from None
    from rsadapt import RsadaptError

    try:
        from rsadapt.resolver import check_device
    except ImportError:  # rsadapt before its resolver module
        from rsadapt.evaluate.model_arg import check_device
    try:
        check_device(value)
    except RsadaptError as exc:  # "--device NAME: why": keep the why
        raise _fail("device", value, str(exc).split(": ", 1)[-1].replace("--device cpu", "device: cpu")) from None
    return value


def threads_for(value: Any) -> int:
    """The torch thread count a worker uses for ``threads`` ("auto": OMP_NUM_THREADS, which CARS sets to 1)."""
    if value == "auto":
        try:
            return max(int(os.environ.get("OMP_NUM_THREADS", "1")), 1)
        except ValueError:
            return 1
    return int(value)


def check_options(conf: dict | None, names: tuple[str, ...] = (METHOD_NAME,)) -> tuple[dict[str, Any], ModelInfo]:
    """The method's keys of ``conf`` with defaults filled in and values checked, and the model's card
    (``names``: the method names the configuration may give)."""
    conf = dict(conf or {})
    used = {key: conf.get(key, default) for key, default in DEFAULTS.items()}
    if used["method"] not in names:
        raise _fail("method", used["method"], f"this is the {' / '.join(names)} method")

    info = model_info(used["model"])
    used["device"] = _device(used["device"])
    used["tta"] = _tta(used["tta"])

    tile = used["tile_size"]
    if tile != "auto" and not (_is_int(tile) and MIN_TILE_SIZE <= tile <= MAX_TILE_SIZE):
        raise _fail("tile_size", tile, f"'auto' or a whole number of pixels in [{MIN_TILE_SIZE}, {MAX_TILE_SIZE}]")
    margin = used["margin"]
    if margin != "auto" and not (_is_int(margin) and margin >= 0):
        raise _fail("margin", margin, "'auto' (the measured receptive reach) or a whole number of pixels >= 0")
    threads = used["threads"]
    if threads != "auto" and not (_is_int(threads) and threads >= 1):
        raise _fail("threads", threads, "'auto' (OMP_NUM_THREADS) or a whole number >= 1")
    for key in ("lr_check", "generate_ambiguity"):
        if not isinstance(used[key], bool):
            raise _fail(key, used[key], "true or false")
    if not isinstance(used["confidence_filtering"], dict):
        raise _fail("confidence_filtering", used["confidence_filtering"], "a mapping (Pandora's; not used here)")

    # CARS's default pipeline asks every method for ["risk", "intervals"] (Pandora's confidence filtering):
    # accepted, and answered with an empty performance map (get_performance_map_parameters)
    perf = used["performance_map_method"]
    perf = [] if perf is None else [perf] if isinstance(perf, str) else perf
    if not isinstance(perf, list) or any(p not in PERFORMANCE_MAP_METHODS for p in perf):
        raise _fail("performance_map_method", used["performance_map_method"],
                    f"CARS's performance maps are {', '.join(PERFORMANCE_MAP_METHODS)} (the rsadapt method declares "
                    f"its performance map empty; output.auxiliary.ambiguity gives 1 - confidence)")
    used["performance_map_method"] = list(perf)

    loader_conf = used["loader_conf"]
    if loader_conf is not None and not (isinstance(loader_conf, dict) and METHOD_NAME in loader_conf):
        raise _fail("loader_conf", loader_conf if not isinstance(loader_conf, dict) else "{...}",
                    "a Pandora configuration does not apply to the rsadapt method; remove loader_conf")
    used["loader_conf"] = None

    bands = used["bands"]
    if bands is not None:
        if not (isinstance(bands, list) and bands and all(isinstance(b, str) and b for b in bands)) \
                or len(set(bands)) != len(bands):
            raise _fail("bands", bands, "a list of distinct CARS band names such as [b0] or [b2, b1, b0], or null")
    if used["band_mode"] not in BAND_MODES:
        raise _fail("band_mode", used["band_mode"], f"one of {', '.join(BAND_MODES)}")
    count = len(bands) if bands is not None else 1
    if count > info.in_chans and used["band_mode"] == "replicate":
        raise _fail("bands", bands, f"{count} bands but {info.name} takes {info.in_chans} (or band_mode: refit)")
    if count < info.in_chans and used["band_mode"] == "replicate" and count != 1:
        raise _fail("bands", bands, f"{count} bands cannot be replicated to the {info.in_chans} of {info.name}; "
                                    f"give {info.in_chans} bands, one band, or band_mode: refit")
    bit_depth = used["bit_depth"]
    if bit_depth is not None and not (_is_int(bit_depth) and 1 <= bit_depth <= 32):
        raise _fail("bit_depth", bit_depth, "the images' bits per pixel (e.g. 12 for Pléiades) or null")
    return used, info


def model_in_chans(used: dict, info: ModelInfo) -> int:
    """The band count the network is built for: the card's, or the given bands' under ``band_mode: refit``."""
    count = len(used["bands"]) if used["bands"] is not None else 1
    return count if used["band_mode"] == "refit" else info.in_chans


def json_schema() -> dict[str, Any]:
    """What CARS's json_checker sees for our keys: anything (the values were checked by :func:`check_options`)."""
    return {key: object for key in DEFAULTS}


__all__ = ["DEFAULTS", "OptionError", "ModelInfo", "model_info", "check_options", "model_in_chans", "threads_for",
           "json_schema"]
