"""What every loss shares: the result type, validated configs, per-scale weights."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from ..errors import RsadaptError
from ..types import ScalePrediction, StereoOutput


@dataclass
class LossResult:
    """``total``: the scalar to backpropagate; ``terms``: named float parts for logs; ``output``: the
    left-view :class:`StereoOutput` of the forward pass (the trainer reuses it for metrics)."""

    total: torch.Tensor
    terms: dict[str, float] = field(default_factory=dict)
    output: StereoOutput | None = None


def merge_config(key: str, defaults: dict[str, Any], cfg: dict[str, Any]) -> dict[str, Any]:
    """Defaults overridden by ``cfg``; an unknown key is a one-line error naming it."""
    unknown = [k for k in cfg if k not in defaults]
    if unknown:
        raise RsadaptError(f"loss {key!r}: unknown option {unknown[0]!r} (allowed: {', '.join(sorted(defaults))})")
    merged = dict(defaults)
    merged.update(cfg)
    return merged


def arch_loss_weights(arch: str | None) -> tuple[float, ...] | None:
    if not arch:
        return None
    from ..plugins import get_host

    host = get_host()
    return host.models.get(arch).loss_weights if arch in host.models else None


def scale_weights(preds: list[ScalePrediction], configured, arch: str | None, key: str) -> list[float]:
    """One weight per prediction, coarse to fine: the configured ones, else the registry's
    ``loss_weights`` of the architecture, else 1 each. Eval-mode outputs (only the final map) get 1."""
    if len(preds) == 1 and preds[0].name == "final" and configured is None:
        return [1.0]
    weights = configured if configured is not None else arch_loss_weights(arch)
    if weights is None:
        return [1.0] * len(preds)
    weights = [float(w) for w in weights]
    if len(weights) != len(preds):
        names = ", ".join(p.name or f"1/{p.scale}" for p in preds)
        raise RsadaptError(f"loss {key!r}: {len(weights)} scale weights {weights} for {len(preds)} outputs ({names})"
                           f"{' of ' + arch if arch else ''}")
    return weights


def model_arch(model) -> str | None:
    card = getattr(model, "card", None)
    return getattr(card, "arch", None) or getattr(model, "arch_name", None)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; an empty mask gives a zero that still carries grad_fn."""
    mask = mask.expand_as(values)
    if not bool(mask.any()):
        return (values.nan_to_num(0.0) * 0.0).sum()
    return values[mask].mean()
