"""The tests of rsadapt as a CARS dense-matching method (plugins/rsadapt_cars).

They run in ``.venv-cars`` (``make test-cars``: cars 1.3 + CPU torch + rsadapt). In any other venv every module
here skips at import (``pytest.importorskip("cars.core")``): ``make test`` collects this folder and skips it.
With ``RSADAPT_REQUIRE_CARS=1`` (what ``make test-cars`` sets) a CARS that does not import is an error instead.
The pipeline tests also need ``../shared/data/cars-gizeh`` and skip without it. Helpers: tilekit.py (single
epipolar tiles), carskit.py (CARS runs of the Gizeh pair), flipped_sign_cars.py (a method with a sign bug).
"""
from __future__ import annotations

import os

import pytest

if os.environ.get("RSADAPT_REQUIRE_CARS") == "1":
    try:
        import cars.core  # noqa: F401
    except ImportError as exc:  # pragma: no cover - a broken .venv-cars
        raise pytest.UsageError(f"RSADAPT_REQUIRE_CARS=1 but CARS does not import: {exc}") from exc
