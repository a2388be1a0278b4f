"""Spec strings: ``kind:location[:more]?key=value&key=value`` → a StereoDataset.

Options every kind understands are handled here (``limit``, ``gt``, ``crop``); ``nodata`` and
``bands`` are passed to the reader, which knows its format's defaults. A reader takes what it knows
from an :class:`Options` and calls :meth:`Options.finish`, so an unknown option is always an error.
"""
from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import unquote

from ..errors import RsadaptError


@dataclass
class ParsedSpec:
    kind: str
    location: str
    options: dict[str, str]
    text: str


def parse_spec(spec: str) -> ParsedSpec:
    if not isinstance(spec, str) or ":" not in spec:
        raise RsadaptError(f"dataset spec {spec!r} is not of the form kind:location[?key=value&...] "
                           f"(see `rsadapt datasets`)")
    head, _, query = spec.partition("?")
    kind, _, location = head.partition(":")
    kind = kind.strip().lower()
    options: dict[str, str] = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        if not key or not eq:
            raise RsadaptError(f"dataset spec {spec!r}: option {item!r} is not key=value")
        if key in options:
            raise RsadaptError(f"dataset spec {spec!r}: option {key!r} given twice")
        options[key] = unquote(value.strip())
    return ParsedSpec(kind, location, options, spec)


class Options(dict):
    """The options of one spec (a ``dict`` of str → str, as the hook promises openers), with typed
    ``pop_*`` helpers. Openers *pop* what they use; leftovers are an error naming them."""

    def __init__(self, options: dict[str, str], spec: str) -> None:
        super().__init__(options)
        self.spec = spec

    def pop(self, key: str, default=None):
        return super().pop(key, default)

    def pop_int(self, key: str, default: int | None = None, minimum: int | None = None) -> int | None:
        value = self.pop(key, None)
        if value is None:
            return default
        try:
            out = int(value)
        except (TypeError, ValueError):
            raise RsadaptError(f"{self.spec}: option {key}={value!r} must be an integer") from None
        if minimum is not None and out < minimum:
            raise RsadaptError(f"{self.spec}: option {key}={value!r} must be ≥ {minimum}")
        return out

    def pop_float(self, key: str, default: float | None = None) -> float | None:
        value = self.pop(key, None)
        if value is None:
            return default
        try:
            return float(value)
        except (TypeError, ValueError):
            raise RsadaptError(f"{self.spec}: option {key}={value!r} must be a number") from None

    def pop_bool(self, key: str, default: bool) -> bool:
        value = self.pop(key, None)
        if value is None:
            return default
        text = str(value).strip().lower()
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
        raise RsadaptError(f"{self.spec}: option {key}={value!r} must be 0/1, true/false")

    def finish(self) -> None:
        if self:
            bad = ", ".join(sorted(self))
            raise RsadaptError(f"{self.spec}: unknown option(s) {bad} for this dataset kind")


def open_spec(spec: str, **overrides):
    """Open the dataset a spec string names; keyword ``overrides`` replace options of the spec."""
    from ..plugins import get_host
    from .transforms import CenterCrop

    parsed = parse_spec(spec)
    for key, value in overrides.items():
        if value is not None:
            parsed.options[key.lower()] = ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
    try:
        entry = get_host().datasets.get(parsed.kind)
    except RsadaptError:
        known = ", ".join(get_host().datasets.kinds())
        raise RsadaptError(f"dataset spec {spec!r}: unknown dataset kind {parsed.kind!r} (known: {known})") from None
    if not parsed.location:
        raise RsadaptError(f"dataset spec {spec!r}: missing location after '{parsed.kind}:'")
    opts = Options(parsed.options, spec)
    limit = opts.pop_int("limit", minimum=1)
    gt = opts.pop_bool("gt", True)
    crop = opts.pop("crop")
    dataset = entry.build_opener()(parsed.location, opts)
    opts.finish()
    dataset.spec = spec
    if not gt:
        dataset.gt = False
    if limit is not None:
        dataset = dataset.subset(range(min(limit, len(dataset))))
    if crop is not None:
        h, _, w = crop.lower().partition("x")
        try:
            size = (int(h), int(w or h))
        except ValueError:
            raise RsadaptError(f"{spec}: option crop={crop!r} must be N or HxW") from None
        dataset = dataset.with_transform(CenterCrop(*size))
    return dataset
