"""The satellite adapter: signed ranges for any network, band normalisation, dataset statistics."""
from .model import SatelliteModel, adapt, build_from_card, make_strategy, flip_output
from .normalize import InputNormalizer, image_zscore, make_normalization
from .signed_range import NativeRange, RangeStrategy, ShiftRange, shift_columns
from .stats import Stats, compute_stats, valid_pixel_mask

__all__ = ["SatelliteModel", "adapt", "make_strategy", "build_from_card", "flip_output", "InputNormalizer",
           "image_zscore", "make_normalization", "NativeRange", "RangeStrategy", "ShiftRange", "shift_columns",
           "Stats", "compute_stats", "valid_pixel_mask"]
