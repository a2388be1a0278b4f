"""Datasets: readers, spec strings, transforms and the synthetic satellite stereo generator.

``rsadapt.load_dataset(spec)`` is the entry point; see docs/data.md."""
from .base import PairRecord, StereoDataset
from .spec import open_spec, parse_spec

__all__ = ["StereoDataset", "PairRecord", "open_spec", "parse_spec"]
