"""The one output type every network, wrapper and the trainer use."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class ScalePrediction:
    """One intermediate prediction.

    ``disparity`` is B×1×h×w at ``1/scale`` of the input resolution; its *values* are always in
    full-resolution pixels (so a loss compares it with the ground truth resampled to h×w, without
    rescaling values). ``name`` identifies the output (e.g. ``"stage2.hg1"``) for per-output weights.
    """

    disparity: torch.Tensor
    scale: int = 1
    name: str = ""


@dataclass
class StereoOutput:
    """Result of ``model(left, right)``.

    - ``disparity``: B×1×H×W float32, full resolution, left-view disparity (x_right = x_left − d).
    - ``multiscale``: predictions for losses, ordered coarse to fine (empty in eval mode is allowed;
      the final prediction is then the only one).
    - ``extras``: anything else (attention maps, validity masks, uncertainties…).
    """

    disparity: torch.Tensor
    multiscale: list[ScalePrediction] = field(default_factory=list)
    extras: dict[str, Any] = field(default_factory=dict)

    def predictions(self) -> list[ScalePrediction]:
        """Multiscale predictions, or the final one alone when there are none."""
        return self.multiscale if self.multiscale else [ScalePrediction(self.disparity, 1, "final")]
