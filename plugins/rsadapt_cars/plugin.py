"""What CARS's ``cars.plugins`` entry point loads: the ``rsadapt`` dense-matching method (:mod:`.method`).

CARS imports every module of that group while ``import cars`` runs, so a plugin that fails to import breaks
CARS for every user of the environment. A CARS without the dense-matching plugin API (before 1.3) gets a
warning here instead, and the method is simply not registered; any other import error is a real bug and
propagates.
"""
from __future__ import annotations

import logging

try:
    from . import method  # noqa: F401  (registers RsadaptMethod under the short name "rsadapt")
except ModuleNotFoundError as exc:
    if not (exc.name or "").startswith(("cars.", "pandora")):
        raise
    logging.getLogger(__name__).warning(
        "rsadapt: this CARS has no dense-matching plugin API (%s is missing; rsadapt[cars] needs cars >= 1.3): "
        "the rsadapt dense-matching method is not available", exc.name)
