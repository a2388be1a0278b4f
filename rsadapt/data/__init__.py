"""Datasets: readers, spec strings, transforms and the synthetic satellite stereo generator."""
