"""rsadapt: turn stereo-matching networks into satellite ones and ship them as a model zoo.

Disparity convention: a left pixel at column x is found in the right image at column x - d
(d signed, float32, full-resolution pixels). Ranges are half-open [dmin, dmax).
"""
from __future__ import annotations

__version__ = "0.1.0"

from .api import create_model, is_model, list_models, load_dataset, model_entry  # noqa: E402
from .card import ModelCard  # noqa: E402
from .errors import RsadaptError  # noqa: E402
from .hookspecs import hookimpl  # noqa: E402
from .plugins import list_plugins, register_plugin, reload_plugins  # noqa: E402
from .registry import Capabilities  # noqa: E402
from .types import ScalePrediction, StereoOutput  # noqa: E402
from . import predict  # noqa: E402  (a callable module: rsadapt.predict(model, left, right, *, tta=None))


def adapt(model, **kwargs):
    """Wrap any network into a satellite model (signed range, band normalisation); see rsadapt.adapter."""
    from .adapter import adapt as _adapt

    return _adapt(model, **kwargs)


def save_pretrained(model, directory, **kwargs):
    """Write ``model.safetensors`` + ``card.json`` for an adapted model."""
    from .zoo import save_pretrained as _save

    return _save(model, directory, **kwargs)


__all__ = ["__version__", "create_model", "list_models", "is_model", "load_dataset", "model_entry",
           "ModelCard", "RsadaptError", "hookimpl", "list_plugins", "register_plugin", "reload_plugins",
           "Capabilities", "StereoOutput", "ScalePrediction", "adapt", "save_pretrained", "predict"]
