"""The model resolver: a model name (:mod:`rsadapt.model_name`) or object → the model a verb or an API call
runs, and the device it runs on.

Every entry point goes through it: ``rsadapt.create_model``, ``--model`` of ``eval`` / ``predict`` /
``export``, ``rsadapt.predict`` and ``rsadapt.evaluate.evaluate``, the trainer's ``model.arch``, ``rsadapt
adapt`` and the study. :func:`parse` is the one classification of a name (architecture, zoo tag, model
folder); :func:`load_trained` loads a zoo tag or folder (weights verified; rebuilt for another band
count or bit depth); :func:`resolve_model` is what ``--model`` means; :func:`check_device` is what
``--device`` means.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import RsadaptError
from .model_name import ModelName, local_dir, parse_model_name


def is_architecture(name: str) -> bool:
    """Whether ``name`` is a registered architecture (``rsadapt models``)."""
    from .plugins import get_host

    return name in get_host().models


def parse(name) -> ModelName:
    """:func:`rsadapt.model_name.parse_model_name` with the registered architectures: a bare word that is
    none of them but names an existing path is a model folder."""
    return parse_model_name(name, is_architecture=is_architecture)


def check_device(name, *, key: str = "--device", allow_auto: bool = False):
    """``torch.device(name)`` when this machine has it, else a one-line error naming ``key`` and the value
    (before any work). ``None`` stays ``None`` (the caller's default); with ``allow_auto``, ``"auto"`` is
    the CUDA GPU when there is one, else the CPU."""
    import torch

    if name is None:
        return None
    if allow_auto and name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    hint = "use 'auto' or 'cpu'" if allow_auto else f"use {key} cpu"
    if isinstance(name, torch.device):
        dev = name
    else:
        try:
            dev = torch.device(str(name))
        except (RuntimeError, ValueError):
            raise RsadaptError(f"{key} {name!r} is not a device name (cpu, cuda, cuda:1, mps)") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RsadaptError(f"{key} {name}: no CUDA GPU is available on this machine ({hint})")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise RsadaptError(f"{key} {name}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
        return dev
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise RsadaptError(f"{key} {name}: MPS is not available on this machine ({hint})")
    try:
        torch.empty(1, device=dev)
    except Exception:  # noqa: BLE001 - any backend refusal means the device is not usable here
        raise RsadaptError(f"{key} {name}: not available on this machine ({hint})") from None
    return dev


def load_trained(name: str | Path, *, pretrained: bool = True, disp_range=None, in_chans: int | None = None,
                 bit_depth: int | None = None, **arch_overrides: Any):
    """The adapted model a zoo tag or model folder names (:func:`rsadapt.zoo.load_model`): the card
    verified (weights loaded strictly when ``pretrained``), rebuilt for ``in_chans`` bands (input convs
    refitted) and ``bit_depth``-bit images when they differ from the card's; ``disp_range`` and
    ``arch_overrides`` replace the card's."""
    from . import zoo

    return zoo.load_model(name, pretrained=pretrained, disp_range=disp_range, in_chans=in_chans, bit_depth=bit_depth,
                          **arch_overrides)


def resolve_model(spec, *, disp_range=None, normalization: str | None = None, in_chans: int | None = None,
                  device=None, bit_depth: int | None = None, api: str | None = None):
    """The adapted model ``spec`` names, in eval mode on ``device``.

    ``spec`` is a zoo tag, a model folder or a bare architecture name (built untrained, adapted to
    ``disp_range`` and ``normalization``, which only a bare architecture takes); an ``nn.Module`` passes
    through. A trained model is rebuilt for ``in_chans`` bands and ``bit_depth``-bit images when they
    differ from its card's. ``api`` names the Python function asking (``"rsadapt.predict"``): an adapted
    model is then returned as given (its train/eval state and device untouched), and a bare network, an
    architecture name or anything but a name is refused with a hint.
    """
    import torch

    dev = check_device(device)
    if api is not None:
        return _api_model(spec, dev, api)
    if isinstance(spec, torch.nn.Module):
        model = spec
    else:
        model = _load(str(spec), disp_range=disp_range, normalization=normalization, in_chans=in_chans,
                      bit_depth=bit_depth)
    model.eval()
    if dev is not None:
        model.to(dev)
    return model


def _api_model(spec, device, api: str):
    from torch import nn

    from .adapter.model import SatelliteModel

    if isinstance(spec, (str, Path)):
        name = str(spec)
        if parse(name).kind == "arch" and is_architecture(name):
            raise RsadaptError(f"{api}: {name!r} is an architecture without weights; name a zoo tag such as "
                               f"'{name}.<tag>' (see `rsadapt zoo list`), a model folder, or pass "
                               f"rsadapt.adapt({name!r}, ...)")
        return resolve_model(name, device=device)
    if isinstance(spec, SatelliteModel):
        return spec
    if isinstance(spec, nn.Module):
        raise RsadaptError(f"{api}: {type(spec).__name__} is a bare network (normalised inputs, its own range); "
                           f"wrap it with rsadapt.adapt(network, disp_range=..., normalization=...) or pass a zoo tag")
    raise RsadaptError(f"{api}: model must be a zoo tag, a model folder or an adapted model, got "
                       f"{type(spec).__name__} {spec!r:.60}")


def _load(spec: str, *, disp_range, normalization, in_chans, bit_depth=None):
    name = parse(spec)
    if name.kind == "arch" and is_architecture(spec):  # a bare architecture: build it untrained
        if disp_range is None or normalization is None:
            raise RsadaptError(f"--model {spec!r} is an architecture without weights: give --disp-range DMIN DMAX "
                               f"and --normalization image to evaluate it untrained, or use a zoo tag / model dir")
        from .adapter import adapt
        from .build import build_network
        from .checks import check_disp_range

        dr = check_disp_range(disp_range, "--disp-range")
        net = build_network(spec, disp_range=dr, in_chans=in_chans or 3)
        return adapt(net, disp_range=dr, normalization=normalization)
    if name.kind == "dir" and not name.path.is_dir():
        raise RsadaptError(f"model directory not found: {name.location}")
    if name.kind == "arch":
        raise RsadaptError(f"unknown model {spec!r}: not an architecture, a zoo tag or a model directory "
                           f"(see `rsadapt models` and `rsadapt zoo list`)")
    for flag, value in (("--disp-range", disp_range), ("--normalization", normalization)):
        if value is not None:  # a trained model's range and normalisation are in its card
            raise RsadaptError(f"{flag} applies to a bare architecture only; {spec!r} is a trained model whose "
                               f"card sets it (drop {flag})")
    return load_trained(local_dir(name.location) if name.kind == "dir" else spec, in_chans=in_chans,
                        bit_depth=bit_depth)


__all__ = ["parse", "is_architecture", "check_device", "load_trained", "resolve_model"]
