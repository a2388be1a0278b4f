"""Evaluation: metrics per dataset (pixel-weighted and image-mean), per-image rows, runtime, saved
predictions with PNG panels, Markdown reports."""
from .core import DEFAULT_MAX_WHOLE_PIXELS, Evaluator, evaluate, json_ready, open_datasets
from .panels import save_panel
from .report import markdown_report

__all__ = ["evaluate", "Evaluator", "open_datasets", "save_panel", "markdown_report", "json_ready",
           "DEFAULT_MAX_WHOLE_PIXELS"]
