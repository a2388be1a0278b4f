"""The model card: the one description of a model instance (timm's pretrained cfg + provenance)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import RsadaptError
from .jsonfile import parse_json, read_json
from .losses import MANNERS as LOSS_MANNERS

DISPARITY_CONVENTION = "left pixel x is at x - d in the right image; right-view d_r: right pixel x at x + d_r in the left"
# how a card's weights were made: a training manner (a loss of rsadapt.losses), or another origin
MANNERS = LOSS_MANNERS + ("pretrain", "converted", "untrained", "teacher")


@dataclass
class Normalization:
    """How raw band values are turned into network inputs: (x - mean[b]) / std[b].

    mode: "dataset" (per-band statistics of the training set), "image" (per-image z-score),
    "imagenet" (ImageNet mean/std on values scaled to [0, 1] by ``scale``), "none".
    """

    mode: str = "image"
    mean: list[float] | None = None
    std: list[float] | None = None
    scale: float | None = None  # divisor mapping raw values to [0, 1] (2**bit_depth - 1), for imagenet


@dataclass
class Weights:
    file: str = "model.safetensors"
    sha256: str = ""
    size: int = 0
    dtype: str = "float32"


@dataclass
class Training:
    data: list[str] = field(default_factory=list)
    manner: str = "untrained"
    recipe: str = ""
    config: dict[str, Any] = field(default_factory=dict)
    epochs: int | None = None
    steps: int | None = None
    stop_reason: str = ""


@dataclass
class ModelCard:
    arch: str
    tag: str = ""
    disp_range: list[int] = field(default_factory=lambda: [-64, 64])
    disparity_convention: str = DISPARITY_CONVENTION
    in_chans: int = 3
    arch_kwargs: dict[str, Any] = field(default_factory=dict)
    range_strategy: str = "native"  # "native" | "shift"
    normalization: Normalization = field(default_factory=Normalization)
    bit_depth: int | None = None
    nodata: float | None = None
    training: Training = field(default_factory=Training)
    metrics: dict[str, Any] = field(default_factory=dict)
    weights: Weights = field(default_factory=Weights)
    license: str = "Apache-2.0"
    source: str = ""
    description: str = ""
    # where third-party weights came from (repository, path, sha256, paper, redistributed: false)
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.arch}.{self.tag}" if self.tag else self.arch

    # -- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, where: str = "card") -> "ModelCard":
        return _build(cls, data, where)

    @classmethod
    def from_json(cls, text: str, *, where: str = "card") -> "ModelCard":
        return cls.from_dict(parse_json(text, where), where=where)

    @classmethod
    def load(cls, path: str | Path) -> "ModelCard":
        return cls.from_dict(read_json(path, "model card"), where=str(path))

    def save(self, path: str | Path) -> None:
        from .utils import atomic_write_text

        atomic_write_text(Path(path), self.to_json())


def _build(cls, data: Any, where: str):
    if not isinstance(data, dict):
        raise RsadaptError(f"{where}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise RsadaptError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(fields)})")
    kwargs = {}
    for key, value in data.items():
        ftype = fields[key].type
        sub = {"Normalization": Normalization, "Weights": Weights, "Training": Training}.get(str(ftype))
        if sub is not None:
            value = _build(sub, value, f"{where}: {key}")
        kwargs[key] = value
    missing = [f.name for f in fields.values()
               if f.name not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise RsadaptError(f"{where}: missing key {missing[0]!r}")
    obj = cls(**kwargs)
    if cls is ModelCard:
        _validate(obj, where)
    return obj


def _validate(card: ModelCard, where: str) -> None:
    dr = card.disp_range
    if not (isinstance(dr, (list, tuple)) and len(dr) == 2 and all(isinstance(v, (int, float)) for v in dr) and dr[0] < dr[1]):
        raise RsadaptError(f"{where}: disp_range must be [dmin, dmax] with dmin < dmax, got {dr!r}")
    card.disp_range = [int(v) if float(v).is_integer() else v for v in dr]
    if card.training.manner not in MANNERS:
        raise RsadaptError(f"{where}: training.manner {card.training.manner!r} not one of {', '.join(MANNERS)}")
    if card.normalization.mode not in ("dataset", "image", "imagenet", "none"):
        raise RsadaptError(f"{where}: normalization.mode {card.normalization.mode!r} not one of dataset, image, imagenet, none")
    if card.range_strategy not in ("native", "shift"):
        raise RsadaptError(f"{where}: range_strategy {card.range_strategy!r} not one of native, shift")
