"""Public entry points: create_model, list_models, is_model, load_dataset."""
from __future__ import annotations

from .build import arch_entry, build_network
from .errors import RsadaptError
from .model_name import split_model_name_tag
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
    arch, tag = split_model_name_tag(name)
    if tag and arch in get_host().models:
        from . import zoo

        return name in zoo.list_tags()
    return False


def model_entry(name: str) -> ArchEntry:
    return arch_entry(name)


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
    """Build a network by architecture name, zoo tag (``arch.tag``) or model folder (``local-dir:DIR``; names
    are read by :func:`rsadapt.resolver.parse`).

    For a bare architecture the network is returned as is (inputs already normalised; see
    ``rsadapt.adapt``). For a zoo tag / local dir the adapted model described by the card is rebuilt
    and its weights loaded strictly when ``pretrained`` (without it the weights are random, and a
    warning says so once per name).
    """
    if not isinstance(name, str):
        raise RsadaptError(f"create_model: name must be an architecture, zoo tag or local-dir:DIR string, "
                           f"got {type(name).__name__} {name!r:.60}")
    from . import resolver

    if resolver.parse(name).kind != "arch":
        if not pretrained:
            _warn_random_weights(name)
        return resolver.load_trained(name, pretrained=pretrained, disp_range=disp_range, in_chans=in_chans, **kwargs)
    if pretrained:
        model_entry(name)  # an unknown name says so first
        raise RsadaptError(f"model {name!r} is an architecture without weights; use a zoo tag such as "
                           f"'{name}.<tag>' (see `rsadapt zoo list`) or pretrained=False")
    return build_network(name, disp_range=disp_range, in_chans=in_chans, **kwargs)


def load_dataset(spec: str, **overrides):
    """Open a dataset from a spec string ``kind:location[?key=value&...]`` (see ``rsadapt datasets``)."""
    from .data.spec import open_spec

    return open_spec(spec, **overrides)
