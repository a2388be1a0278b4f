"""Lazy registries of architectures and dataset kinds, filled by plugins through the hooks."""
from __future__ import annotations

import fnmatch
import importlib
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from .errors import RegistryError


def resolve_callable(target: str | Callable, what: str) -> Callable:
    """Turn a ``"module:attr"`` string into the object it names (imported on first use)."""
    if callable(target):
        return target
    module_name, _, attr = str(target).partition(":")
    if not attr:
        raise RegistryError(f"{what}: factory {target!r} is not of the form 'module:function'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise RegistryError(f"{what}: cannot import {module_name!r}: {exc}") from exc
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as exc:
            raise RegistryError(f"{what}: {module_name!r} has no attribute {attr!r}") from exc
    return obj


@dataclass(frozen=True)
class InputConv:
    """A convolution weight whose input channels follow the band count: ``lead`` channels that do not
    (e.g. a disparity map fed beside the image), then ``groups`` blocks of one channel per band (e.g.
    [image | x-gradient | y-gradient] is ``groups=3``). Weights saved for another band count are
    refitted block by block (:func:`rsadapt.nn.adapt_input_conv`)."""

    key: str
    lead: int = 0
    groups: int = 1


def _input_convs(value) -> tuple[InputConv, ...]:
    if value is None or value == "":
        return ()
    items = (value,) if isinstance(value, (str, InputConv)) else tuple(value)
    convs = []
    for item in items:
        if isinstance(item, str) and item:
            convs.append(InputConv(item))
        elif isinstance(item, InputConv):
            convs.append(item)
        else:
            raise RegistryError(f"Capabilities.first_conv: {item!r} is not a state_dict key or an InputConv")
    return tuple(convs)


@dataclass(frozen=True)
class Capabilities:
    """What an architecture can do, declared at registration (listing never builds a network).

    - ``signed_range``: accepts ``disp_range`` with dmin < 0 natively (else the adapter shifts).
    - ``divisor``: input H and W are padded to a multiple of this internally.
    - ``range_divisor``: dmin/dmax are rounded outward to multiples of this.
    - ``band_counts``: accepted input band counts; ``None`` means any.
    - ``default_range``: ``(dmin, dmax)`` used when none is given.
    - ``first_conv``: the state_dict key(s) of the input convolution(s) whose input channels are the
      bands (a key, an :class:`InputConv`, or a tuple of them), as timm's pretrained configs name it.
      Weights saved for another band count are refitted there, and only there, when they are loaded
      (``load_state_dict``, ``rsadapt convert``, the zoo). A network may override it per instance with
      a ``first_conv`` attribute (when the key depends on its options, e.g. a timm backbone).
    """

    signed_range: bool = True
    divisor: int = 1
    range_divisor: int = 1
    band_counts: tuple[int, ...] | None = None
    default_range: tuple[int, int] = (-64, 64)
    first_conv: tuple[InputConv, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "first_conv", _input_convs(self.first_conv))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["band_counts"] = list(self.band_counts) if self.band_counts is not None else None
        d["default_range"] = list(self.default_range)
        d["first_conv"] = [c.key if (c.lead, c.groups) == (0, 1) else asdict(c) for c in self.first_conv]
        return d


@dataclass
class ArchEntry:
    name: str
    factory: str | Callable
    capabilities: Capabilities
    plugin: str
    description: str = ""
    family: str = ""
    loss_weights: tuple[float, ...] | None = None
    default_kwargs: dict[str, Any] = field(default_factory=dict)

    def build_factory(self) -> Callable:
        return resolve_callable(self.factory, f"model {self.name!r} (plugin {self.plugin})")


@dataclass
class DatasetEntry:
    kind: str
    opener: str | Callable
    plugin: str
    description: str = ""

    def build_opener(self) -> Callable:
        return resolve_callable(self.opener, f"dataset kind {self.kind!r} (plugin {self.plugin})")


class ModelRegistry:
    def __init__(self) -> None:
        self._entries: dict[str, ArchEntry] = {}

    def register(self, name: str, factory: str | Callable, *, capabilities: Capabilities | None = None,
                 description: str = "", family: str = "", loss_weights=None, default_kwargs=None,
                 plugin: str = "<python>") -> ArchEntry:
        if not isinstance(name, str) or not name or "." in name or ":" in name:
            raise RegistryError(f"plugin {plugin}: invalid architecture name {name!r} (no '.' or ':')")
        if name in self._entries:
            other = self._entries[name].plugin
            raise RegistryError(f"model {name!r} registered twice: by plugin {other!r} and by plugin {plugin!r} "
                                f"(plugin {other!r}, registered first, keeps it)")
        if capabilities is None:
            capabilities = Capabilities()
        if not isinstance(capabilities, Capabilities):
            raise RegistryError(f"plugin {plugin}: capabilities of {name!r} must be rsadapt.Capabilities")
        if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
            raise RegistryError(f"plugin {plugin}: factory of {name!r} must be callable or 'module:function'")
        entry = ArchEntry(name, factory, capabilities, plugin, description, family or name.split("_")[0],
                          tuple(loss_weights) if loss_weights is not None else None, dict(default_kwargs or {}))
        self._entries[name] = entry
        return entry

    def register_variants(self, factory: str | Callable, variants: dict, *, family: str = "",
                          plugin: str = "<python>", **common) -> list[ArchEntry]:
        """One factory, several named settings of it — each variant name written once:
        ``variants = {"net": ("description", {}), "net_lite": ("description", {"width": 8}), ...}``.
        A variant's settings become its entry's ``default_kwargs`` (the caller's options override them,
        and a card records only those, so ``arch`` alone rebuilds the variant). ``family`` defaults to
        the shortest name; ``common`` (capabilities, loss_weights…) applies to every variant."""
        if not variants:
            raise RegistryError(f"plugin {plugin}: register_variants needs at least one variant")
        family = family or min(variants, key=len)
        entries = []
        for name, spec in variants.items():
            description, settings = (spec, {}) if isinstance(spec, str) else spec
            entries.append(self.register(name, factory, description=description, family=family,
                                         default_kwargs=settings, plugin=plugin, **common))
        return entries

    def get(self, name: str) -> ArchEntry:
        try:
            return self._entries[name]
        except KeyError:
            close = fnmatch.filter(self._entries, f"*{name.split('_')[0]}*")
            hint = f"; similar: {', '.join(sorted(close))}" if close else ""
            raise RegistryError(f"unknown model {name!r}{hint} (see `rsadapt models`)") from None

    def names(self, pattern: str = "*") -> list[str]:
        return sorted(n for n in self._entries if fnmatch.fnmatchcase(n, pattern))

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def remove_plugin(self, plugin: str) -> None:
        for name in [n for n, e in self._entries.items() if e.plugin == plugin]:
            del self._entries[name]


class DatasetRegistry:
    def __init__(self) -> None:
        self._entries: dict[str, DatasetEntry] = {}

    def register(self, kind: str, opener: str | Callable, *, description: str = "",
                 plugin: str = "<python>") -> DatasetEntry:
        if not isinstance(kind, str) or not kind.isidentifier():
            raise RegistryError(f"plugin {plugin}: invalid dataset kind {kind!r}")
        if kind in self._entries:
            raise RegistryError(f"dataset kind {kind!r} registered twice: by plugin "
                                f"{self._entries[kind].plugin!r} and by plugin {plugin!r} (plugin "
                                f"{self._entries[kind].plugin!r}, registered first, keeps it)")
        entry = DatasetEntry(kind, opener, plugin, description)
        self._entries[kind] = entry
        return entry

    def get(self, kind: str) -> DatasetEntry:
        try:
            return self._entries[kind]
        except KeyError:
            raise RegistryError(f"unknown dataset kind {kind!r}; known: {', '.join(sorted(self._entries))}") from None

    def kinds(self) -> list[str]:
        return sorted(self._entries)

    def entries(self) -> list[DatasetEntry]:
        return [self._entries[k] for k in self.kinds()]

    def remove_plugin(self, plugin: str) -> None:
        for kind in [k for k, e in self._entries.items() if e.plugin == plugin]:
            del self._entries[kind]


class ScopedRegistry:
    """What a hook receives: registrations are attributed to the calling plugin."""

    def __init__(self, target: ModelRegistry | DatasetRegistry, plugin: str) -> None:
        self._target = target
        self._plugin = plugin

    def register(self, *args, **kwargs):
        kwargs["plugin"] = self._plugin
        return self._target.register(*args, **kwargs)

    def register_variants(self, *args, **kwargs):
        kwargs["plugin"] = self._plugin
        return self._target.register_variants(*args, **kwargs)
