"""Markdown report of an :func:`rsadapt.evaluate.evaluate` result."""
from __future__ import annotations

import math
from typing import Any

_COLUMNS = ("epe", "d1", "d1_abs3", "bad0.5", "bad1", "bad2", "bad3", "rmse")
_PERCENT = {"d1", "d1_abs3", "bad0.5", "bad1", "bad2", "bad3"}


def _fmt(key: str, value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{100 * value:.2f}" if key in _PERCENT else f"{value:.3f}"


def _header() -> list[str]:
    names = [f"{k} (%)" if k in _PERCENT else f"{k} (px)" for k in _COLUMNS]
    return ["| dataset | weighting | " + " | ".join(names) + " | images | pixels | s/img |",
            "|---|---|" + "---:|" * (len(_COLUMNS) + 3)]


def markdown_report(result: dict[str, Any], *, per_image: bool = True) -> str:
    lines = [f"# Evaluation of `{result['model']}`", ""]
    lines += _header()
    for name, ds in result["datasets"].items():
        pixel = " | ".join(_fmt(k, ds.get(k)) for k in _COLUMNS)
        image = " | ".join(_fmt(k, ds["image_mean"].get(k)) for k in _COLUMNS)
        tail = f" | {ds['n_images']} | {ds['n_pixels']} | {ds['seconds_per_image']:.3f} |"
        lines.append(f"| `{name}` | pixel | {pixel}{tail}")
        lines.append(f"| `{name}` | image mean | {image} | | | |")
    if per_image:
        for name, ds in result["datasets"].items():
            lines += ["", f"## `{name}` per image", "",
                      "| id | " + " | ".join(_COLUMNS) + " | pixels | s |", "|---|" + "---:|" * (len(_COLUMNS) + 2)]
            for row in ds["per_image"]:
                vals = " | ".join(_fmt(k, row.get(k)) for k in _COLUMNS)
                lines.append(f"| {row['id']} | {vals} | {row['n_pixels']} | {row.get('seconds', float('nan')):.3f} |")
    return "\n".join(lines) + "\n"
