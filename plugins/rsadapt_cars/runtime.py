"""The model of a process: loaded on first use, once per process, never at import, never downloaded.

CARS pickles the dense-matching method into every task and restarts its workers (``max_tasks_per_worker``):
the method object carries only its configuration, and each process loads the network it names the first
time a tile needs it (from the zoo on disk, weights verified: :func:`rsadapt.create_model`). The receptive
reach (the margin CARS adds around a tile) is measured once per process and model too.
"""
from __future__ import annotations

import time
from typing import Any

_MODELS: dict[tuple, Any] = {}
_REACH: dict[tuple, int] = {}
# how many times this process built a model (tests check it stays at one per configuration)
LOADS: dict[tuple, int] = {}

# the probe of rsadapt's `--overlap auto` (rsadapt.predict.border_reach); a network with a global operation
# moves its whole output a little, and the reach then reads as half the probe: that is the margin used
REACH_PROBE = 256


def model_key(name: str, in_chans: int | None, bit_depth: int | None, device: str) -> tuple:
    return (str(name), in_chans, bit_depth, str(device))


def get_model(name: str, *, in_chans: int | None = None, bit_depth: int | None = None, device: str = "cpu",
              log=None):
    """The adapted model ``name`` (zoo tag, ``local-dir:DIR`` or folder) in eval mode on ``device``; built
    and its weights verified the first time this process asks for this configuration."""
    key = model_key(name, in_chans, bit_depth, device)
    model = _MODELS.get(key)
    if model is not None:
        return model
    import rsadapt

    start = time.perf_counter()
    model = rsadapt.create_model(name, pretrained=True, in_chans=in_chans, bit_depth=bit_depth)
    model.eval().to(device)
    _MODELS[key] = model
    LOADS[key] = LOADS.get(key, 0) + 1
    if log is not None:
        lo, hi = model.disp_range
        log(f"rsadapt: loaded {name} ({model.arch}, {model.in_chans} band(s), range [{lo}, {hi}) in rsadapt's sign, "
            f"{model.card.normalization.mode} normalisation) on {device} in {time.perf_counter() - start:.1f} s")
    return model


def set_threads(count: int) -> None:
    """torch's intra-op threads of this process (CARS runs one worker per core with OMP_NUM_THREADS=1)."""
    import torch

    if torch.get_num_threads() != count:
        torch.set_num_threads(count)


def receptive_reach(name: str, model, device: str = "cpu") -> int:
    """How far (px) a tile border still moves the model's output: rsadapt's ``--overlap auto`` measure."""
    key = (str(name), str(device), tuple(model.disp_range), int(model.in_chans))
    if key not in _REACH:
        from rsadapt.predict import border_reach

        _REACH[key] = int(border_reach(model, size=REACH_PROBE, device=device))
    return _REACH[key]


def clear() -> None:
    """Forget this process's models (tests)."""
    _MODELS.clear()
    _REACH.clear()
    LOADS.clear()


__all__ = ["get_model", "set_threads", "receptive_reach", "LOADS", "REACH_PROBE", "clear"]
