"""Weights of ``../shared/reference/README.md``: every tensor regenerated from its state_dict key, so
the golden outputs there can be reproduced without storing any weights."""
from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

import torch


def recipe_tensor(key: str, shape) -> torch.Tensor:
    """The README's value for one key: a generator seeded with the CRC-32 of the key."""
    shape = tuple(int(s) for s in shape)
    g = torch.Generator().manual_seed(zlib.crc32(key.encode()))
    if key.endswith("num_batches_tracked"):
        return torch.zeros(shape, dtype=torch.long)
    if key.endswith("running_var"):
        return 0.5 + torch.rand(shape, generator=g)
    if key.endswith("running_mean"):
        return 0.1 * torch.randn(shape, generator=g)
    if len(shape) >= 2:
        return torch.randn(shape, generator=g) * math.sqrt(1.0 / math.prod(shape[1:]))
    if key.endswith("weight"):
        return 1.0 + 0.1 * torch.randn(shape, generator=g)
    return 0.1 * torch.randn(shape, generator=g)


def recipe_state_dict(shapes_json: Path) -> dict[str, torch.Tensor]:
    """The authors' state_dict (names and shapes from ``*_state_dict_shapes.json``) with recipe values."""
    shapes = json.loads(Path(shapes_json).read_text())
    return {key: recipe_tensor(key, shape) for key, shape in shapes.items()}


def disparity_error(pred: torch.Tensor, golden: torch.Tensor) -> tuple[float, float, float]:
    """(mean, 99th percentile, max) of |pred − golden| in px."""
    diff = (pred.reshape(golden.shape[-2:]).double() - golden.reshape(golden.shape[-2:]).double()).abs().flatten()
    return float(diff.mean()), float(torch.quantile(diff, 0.99)), float(diff.max())
