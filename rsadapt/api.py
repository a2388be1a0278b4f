"""Public entry points: create_model, list_models, is_model, load_dataset."""
from __future__ import annotations

from typing import Any

from .errors import RsadaptError
from .plugins import get_host
from .registry import ArchEntry


def list_models(pattern: str = "*", *, pretrained: bool = False) -> list[str]:
    """Registered architecture names matching ``pattern`` (fnmatch); with ``pretrained=True`` the
    zoo tags (``arch.tag``) instead. Nothing is built."""
    if pretrained:
        import fnmatch

        from . import zoo

        return sorted(t for t in zoo.list_tags() if fnmatch.fnmatchcase(t, pattern))
    return get_host().models.names(pattern)


def is_model(name: str) -> bool:
    if name in get_host().models:
        return True
    arch, _, tag = name.partition(".")
    if tag and arch in get_host().models:
        from . import zoo

        return name in zoo.list_tags()
    return False


def model_entry(name: str) -> ArchEntry:
    return get_host().models.get(name)


def check_disp_range(disp_range: Any, where: str = "disp_range") -> tuple[int, int]:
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


_warned_random: set[str] = set()


def _warn_random_weights(name: str) -> None:
    if name in _warned_random:
        return
    _warned_random.add(name)
    import warnings

    warnings.warn(f"rsadapt: warning: create_model({name!r}) without pretrained=True returns the architecture "
                  f"with random weights; pass pretrained=True to load (and verify) the zoo weights",
                  UserWarning, stacklevel=3)


def create_model(name: str, *, disp_range=None, in_chans: int | None = None, pretrained: bool = False, **kwargs):
    """Build a network by architecture name, zoo tag (``arch.tag``) or ``local-dir:DIR``.

    For a bare architecture the network is returned as is (inputs already normalised; see
    ``rsadapt.adapt``). For a zoo tag / local dir the adapted model described by the card is rebuilt
    and its weights loaded strictly when ``pretrained`` (without it the weights are random, and a
    warning says so once per name).
    """
    if not isinstance(name, str):
        raise RsadaptError(f"create_model: name must be an architecture, zoo tag or local-dir:DIR string, "
                           f"got {type(name).__name__} {name!r:.60}")
    if name.startswith("local-dir:") or "." in name or "/" in name:
        from . import zoo

        if not pretrained:
            _warn_random_weights(name)
        return zoo.load_model(name, pretrained=pretrained, disp_range=disp_range, in_chans=in_chans, **kwargs)
    entry = model_entry(name)
    caps = entry.capabilities
    dr = check_disp_range(disp_range if disp_range is not None else caps.default_range)
    if in_chans is None:
        in_chans = 3
    if not isinstance(in_chans, int) or in_chans < 1:
        raise RsadaptError(f"in_chans must be a positive integer, got {in_chans!r}")
    if caps.band_counts is not None and in_chans not in caps.band_counts:
        raise RsadaptError(f"model {name!r} takes {', '.join(map(str, caps.band_counts))} bands, not in_chans={in_chans}")
    if pretrained:
        raise RsadaptError(f"model {name!r} is an architecture without weights; use a zoo tag such as "
                           f"'{name}.<tag>' (see `rsadapt zoo list`) or pretrained=False")
    params = dict(entry.default_kwargs)
    params.update(kwargs)
    model = entry.build_factory()(disp_range=dr, in_chans=in_chans, **params)
    model.arch_name = name
    # A network may pin what it resolved itself (gwc_timm: the backbone it picked), so that the card
    # built from ``arch_kwargs`` rebuilds the same network on a machine with other packages.
    model.arch_kwargs = {**dict(kwargs), **dict(getattr(model, "resolved_arch_kwargs", None) or {})}
    model.capabilities = caps
    if hasattr(model, "register_forward_pre_hook"):
        model.register_forward_pre_hook(check_tensor_inputs, with_kwargs=True)
    return model


def load_dataset(spec: str, **overrides):
    """Open a dataset from a spec string ``kind:location[?key=value&...]`` (see ``rsadapt datasets``)."""
    from .data.spec import open_spec

    return open_spec(spec, **overrides)
