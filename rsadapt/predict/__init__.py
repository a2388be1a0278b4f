"""Whole-scene inference: tiles with feathered blending and bounded memory, scene files in and GeoTIFFs out,
batches, and the numpy API.

- :mod:`.geometry`: tile windows, blending weights, the overlap a model needs, ``--tile`` / ``--overlap`` checks;
- :mod:`.tiling`: :class:`TiledPredictor` over any raster (files, arrays), input masks, scene statistics;
- :mod:`.scene`: :func:`predict_scene`, one scene's files to its GeoTIFFs;
- :mod:`.confidence`: the left-right check's confidence map and validity bitmask;
- :mod:`.batch`: batch specs (folders, list files, datasets) and :func:`predict_batch`;
- :mod:`.arrays`: ``rsadapt.predict(model, left, right)`` on numpy arrays or image paths.

The package is callable: ``rsadapt.predict(model, left, right, ...)`` is :func:`rsadapt.predict.arrays.predict`.
(``import rsadapt.predict`` binds this package to the name ``predict`` on ``rsadapt``, so a function of
that name could not live beside it; making the package itself callable keeps both spellings working.)
"""
from __future__ import annotations

import sys as _sys
import types as _types

from .arrays import Prediction
from .arrays import predict as predict_arrays
from .batch import batch_pairs, plan_batch, predict_batch
from .confidence import lr_products
from .geometry import (DEFAULT_OVERLAP, DEFAULT_TILE, PREDICT_OVERLAP, auto_overlap, blend_weights, border_reach,
                       check_range_width, check_tile_arguments, check_tiling, model_divisor, overlap_for_reach,
                       resolve_overlap, row_bands, tile_starts)
from .scene import SceneOutputs, predict_scene
from .tiling import (MEMORY_LIMIT_ENV, OUTPUT_NODATA, ArrayRaster, TiledPredictor, check_cost_volume, count_nonfinite,
                     cost_volume_bytes, data_mask, finite_or_zero, memory_limit, scene_band_stats)

__all__ = ["TiledPredictor", "ArrayRaster", "tile_starts", "row_bands", "blend_weights", "data_mask",
           "scene_band_stats", "finite_or_zero", "count_nonfinite", "check_tiling", "check_tile_arguments",
           "check_cost_volume", "cost_volume_bytes", "memory_limit", "MEMORY_LIMIT_ENV", "model_divisor",
           "border_reach", "overlap_for_reach", "auto_overlap", "predict_scene", "predict_batch", "batch_pairs",
           "plan_batch", "SceneOutputs", "lr_products", "Prediction", "predict_arrays", "DEFAULT_TILE",
           "DEFAULT_OVERLAP", "PREDICT_OVERLAP", "resolve_overlap", "check_range_width", "OUTPUT_NODATA"]


class _CallablePackage(_types.ModuleType):
    def __call__(self, model, left, right, **kwargs):
        """``rsadapt.predict(model, left, right, *, tta=None, confidence=False, ...)``: see
        :func:`rsadapt.predict.arrays.predict`."""
        return predict_arrays(model, left, right, **kwargs)


def _signature():
    import inspect

    return inspect.signature(predict_arrays)


_sys.modules[__name__].__class__ = _CallablePackage
__signature__ = _signature()
