"""``--model M`` as every verb reads it: a zoo tag, ``local-dir:DIR``, DIR, or a bare architecture name
(with a range and a normalisation: an untrained adapted model, for smoke runs and tests)."""
from __future__ import annotations

from pathlib import Path

from ..errors import RsadaptError


def check_device(name):
    """``torch.device(name)`` when this machine has it; else a one-line error naming it (before any work)."""
    import torch

    if name is None:
        return None
    if isinstance(name, torch.device):
        dev = name
    else:
        try:
            dev = torch.device(str(name))
        except (RuntimeError, ValueError):
            raise RsadaptError(f"--device {name!r} is not a device name (cpu, cuda, cuda:1, mps)") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RsadaptError(f"--device {name}: no CUDA GPU is available on this machine (use --device cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise RsadaptError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
        return dev
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise RsadaptError(f"--device {name}: MPS is not available on this machine (use --device cpu)")
    try:
        torch.empty(1, device=dev)
    except Exception:  # noqa: BLE001 - any backend refusal means the device is not usable here
        raise RsadaptError(f"--device {name}: not available on this machine (use --device cpu)") from None
    return dev


def resolve_model(spec, *, disp_range=None, normalization: str | None = None, in_chans: int | None = None,
                  device=None, bit_depth: int | None = None):
    """The adapted model ``spec`` names, in eval mode on ``device``. An ``nn.Module`` passes through.
    A trained model is rebuilt for ``in_chans`` bands (input convs refitted) and ``bit_depth``-bit images
    when they differ from its card's (:func:`rsadapt.zoo.load_model`)."""
    import torch

    dev = check_device(device)
    if isinstance(spec, torch.nn.Module):
        model = spec
    else:
        model = _load(str(spec), disp_range=disp_range, normalization=normalization, in_chans=in_chans,
                      bit_depth=bit_depth)
    model.eval()
    if dev is not None:
        model.to(dev)
    return model


def _load(spec: str, *, disp_range, normalization, in_chans, bit_depth=None):
    from ..api import check_disp_range, create_model
    from ..plugins import get_host

    if spec in get_host().models:  # a bare architecture: build it untrained
        if disp_range is None or normalization is None:
            raise RsadaptError(f"--model {spec!r} is an architecture without weights: give --disp-range DMIN DMAX "
                               f"and --normalization image to evaluate it untrained, or use a zoo tag / model dir")
        from ..adapter import adapt

        dr = check_disp_range(disp_range, "--disp-range")
        net = create_model(spec, disp_range=dr, in_chans=in_chans or 3)
        return adapt(net, disp_range=dr, normalization=normalization)
    path_text = spec[len("local-dir:"):] if spec.startswith("local-dir:") else spec
    looks_like_path = spec.startswith("local-dir:") or "/" in spec or Path(spec).exists()
    if looks_like_path and not Path(path_text).is_dir():
        raise RsadaptError(f"model directory not found: {path_text}")
    if not looks_like_path and "." not in spec:
        raise RsadaptError(f"unknown model {spec!r}: not an architecture, a zoo tag or a model directory "
                           f"(see `rsadapt models` and `rsadapt zoo list`)")
    for flag, value in (("--disp-range", disp_range), ("--normalization", normalization)):
        if value is not None:  # a trained model's range and normalisation are in its card
            raise RsadaptError(f"{flag} applies to a bare architecture only; {spec!r} is a trained model whose "
                               f"card sets it (drop {flag})")
    try:
        from .. import zoo
    except ModuleNotFoundError as exc:
        if exc.name == "rsadapt.zoo":
            raise RsadaptError(f"cannot load {spec!r}: rsadapt.zoo is not available in this installation") from None
        raise
    return zoo.load_model(f"local-dir:{path_text}" if looks_like_path else spec, pretrained=True, in_chans=in_chans,
                          bit_depth=bit_depth)
