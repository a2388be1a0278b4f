"""Shared pieces of the plugins' CPU inference fast paths (conv + BN folding caches)."""
from __future__ import annotations

import torch


def tensor_key(t: torch.Tensor) -> tuple:
    """What tells that a cached derivative of ``t`` is stale: its storage address, version counter, dtype
    and device. An inference tensor (a model loaded under ``torch.inference_mode``) has no version
    counter, and cannot be changed in place outside inference mode either, so its address suffices."""
    version = -1 if t.is_inference() else t._version
    return (t.data_ptr(), version, t.dtype, t.device)
