"""``rsadapt.predict(model, left, right)`` on numpy arrays: lives in :mod:`rsadapt.predict.arrays`
(this name is kept for callers that import it from here)."""
from .predict.arrays import DEFAULT_MAX_WHOLE_PIXELS, Prediction, predict

__all__ = ["predict", "Prediction", "DEFAULT_MAX_WHOLE_PIXELS"]
