"""Training losses. ``build_loss(manner, arch=None, **cfg)`` → ``loss(model, batch) -> LossResult``.

Manners (each a module with its documented ``DEFAULTS`` and ``CONFIG_KEY``): ``supervised``
(:mod:`.supervised`), ``unsupervised`` (:mod:`.unsupervised`), ``unsupervised_attention``
(:mod:`.attention`). The loss runs the forward passes it needs on ``batch["left"]``/``batch["right"]``
(raw band values; the SatelliteModel normalises).
"""
from __future__ import annotations

from ..errors import RsadaptError
from .base import LossResult
from .consistency import consistency_error, dataset_consistency_error, image_data_mask
from .warping import occlusion_mask, warp_left_to_right, warp_right_to_left

MANNERS = ("supervised", "unsupervised", "unsupervised_attention")
LABEL_FREE_MANNERS = ("unsupervised", "unsupervised_attention")  # the manners that read no ground truth


def _factory(manner: str):
    if manner == "supervised":
        from .supervised import SupervisedLoss

        return SupervisedLoss
    if manner == "unsupervised":
        from .unsupervised import UnsupervisedLoss

        return UnsupervisedLoss
    if manner == "unsupervised_attention":
        from .attention import AttentionUnsupervisedLoss

        return AttentionUnsupervisedLoss
    raise RsadaptError(f"unknown training manner {manner!r} (one of {', '.join(MANNERS)})")


def build_loss(manner: str, arch: str | None = None, **cfg):
    """The loss of a training manner, its options merged over the module's defaults (unknown → error)."""
    return _factory(manner)(arch=arch, **cfg)


def loss_defaults(manner: str) -> dict:
    import importlib

    _factory(manner)
    module = importlib.import_module(f"{__name__}.{ {'unsupervised_attention': 'attention'}.get(manner, manner) }")
    return dict(module.DEFAULTS)


__all__ = ["MANNERS", "LABEL_FREE_MANNERS", "LossResult", "build_loss", "loss_defaults", "consistency_error", "dataset_consistency_error",
           "image_data_mask", "occlusion_mask", "warp_left_to_right", "warp_right_to_left"]
