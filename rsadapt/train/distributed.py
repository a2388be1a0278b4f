"""The trainer's name for the torchrun process group, which lives in :mod:`rsadapt.parallel` (``predict``
uses it too)."""
from __future__ import annotations

from ..parallel import DistContext, setup_distributed

__all__ = ["DistContext", "setup_distributed"]
