"""Checkpoints: every tensor in one safetensors file, everything else in a JSON file beside it.

``checkpoints/step_XXXXXXXX.safetensors`` holds the weights (``model.*``), the optimiser tensors
(``optim.<param id>.<name>``) and the torch RNG states; ``step_XXXXXXXX.json`` holds the step, epoch,
position inside the epoch, the optimiser's groups and scalar state, the schedule, the numpy / python
RNG states, the early-stop state and the evaluation history. Both are written atomically (temp file +
rename) and the JSON last, so a checkpoint whose JSON exists is complete.

The JSON also stores the size and sha256 of the tensor file (``tensors_size``, ``tensors_sha256``) and
the sha256 of its own content (``json_sha256``, over the canonical JSON of every other key); resuming
verifies both, so a truncated or bit-flipped checkpoint is refused with a line naming the file instead
of loading wrong weights. Checkpoints written before the checksums existed still load, with a warning.
"""
from __future__ import annotations

import hashlib
import json
import random
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ..errors import RsadaptError
from ..utils import atomic_write_bytes, atomic_write_text

FORMAT_VERSION = 1
_NAME = re.compile(r"^step_(\d{8})\.json$")


def _cpu(t: torch.Tensor) -> torch.Tensor:
    # safetensors refuses tensors sharing storage; a contiguous CPU copy of each is always accepted
    return t.detach().to("cpu").contiguous().clone()


def model_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: _cpu(v) for k, v in model.state_dict().items()}


def save_weights(model: torch.nn.Module, path: Path, metadata: dict[str, Any] | None = None) -> None:
    """Model weights alone (``best.safetensors``); ``metadata`` values are stored as JSON strings."""
    meta = {k: json.dumps(v) for k, v in (metadata or {}).items()}
    atomic_write_bytes(Path(path), st_save(model_tensors(model), metadata=meta))


def load_weights(model: torch.nn.Module, path: Path) -> dict[str, Any]:
    """Load ``save_weights`` output strictly; returns its metadata."""
    from safetensors import safe_open

    path = Path(path)
    data = st_load(path.read_bytes())
    model.load_state_dict(data, strict=True)
    with safe_open(str(path), framework="pt") as fh:
        return {k: json.loads(v) for k, v in (fh.metadata() or {}).items()}


def rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, pystate, pygauss = random.getstate()
    return tensors, {"numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
                     "python": [version, list(pystate), pygauss]}


def set_rng_state(tensors: dict[str, torch.Tensor], states: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    kind, keys, pos, has_gauss, gauss = states["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, pystate, pygauss = states["python"]
    random.setstate((version, tuple(pystate), pygauss))


def _split_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, state in sd["state"].items():
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{pid}.{name}"] = _cpu(value)
            else:
                scalars.setdefault(str(pid), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _join_optimizer(tensors: dict[str, torch.Tensor], info: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = value
    for pid, values in info["scalars"].items():
        state.setdefault(int(pid), {}).update(values)
    return {"state": state, "param_groups": info["param_groups"]}


def checkpoint_paths(run_dir: Path, step: int) -> tuple[Path, Path]:
    base = Path(run_dir) / "checkpoints" / f"step_{step:08d}"
    return base.with_suffix(".safetensors"), base.with_suffix(".json")


def save_checkpoint(run_dir: Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    state: dict[str, Any], keep_last: int) -> Path:
    """Write the checkpoint of ``state["step"]`` and drop all but the ``keep_last`` newest."""
    tensors = {f"model.{k}": v for k, v in model_tensors(model).items()}
    opt_tensors, opt_info = _split_optimizer(optimizer)
    rng_tensors, rng_info = rng_state()
    tensors.update(opt_tensors)
    tensors.update(rng_tensors)
    weights_path, json_path = checkpoint_paths(run_dir, int(state["step"]))
    blob = st_save(tensors)
    atomic_write_bytes(weights_path, blob)
    payload = {"format": FORMAT_VERSION, **state, "optimizer": opt_info, "rng": rng_info,
               "tensors": weights_path.name, "tensors_size": len(blob),
               "tensors_sha256": hashlib.sha256(blob).hexdigest()}
    payload["json_sha256"] = _json_digest(payload)
    atomic_write_text(json_path, json.dumps(payload, allow_nan=True) + "\n")
    for old in list_checkpoints(run_dir)[:-keep_last]:
        for p in checkpoint_paths(run_dir, old):
            p.unlink(missing_ok=True)
    _remove_stale_temps(weights_path.parent)
    return json_path


def _json_digest(payload: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of ``payload`` without its own checksum (floats round-trip exactly)."""
    body = {k: v for k, v in payload.items() if k != "json_sha256"}
    body = json.loads(json.dumps(body, allow_nan=True))  # as it reads back: tuples as lists, int keys as text
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=True).encode("utf-8")).hexdigest()


def _remove_stale_temps(folder: Path) -> None:
    """Temp files a killed run left behind (``.step_*.tmp``); only the writing process calls this, after
    its own temp files were renamed."""
    for p in Path(folder).glob(".step_*.tmp"):
        try:
            p.unlink()
        except OSError:
            pass


def verify_checkpoint(run_dir: Path, step: int) -> tuple[dict[str, Any], bytes]:
    """``(JSON state, tensor bytes)`` of one checkpoint after checking both against their checksums."""
    weights_path, json_path = checkpoint_paths(run_dir, step)
    try:
        info = json.loads(json_path.read_text())
        blob = weights_path.read_bytes()
    except (OSError, ValueError) as exc:
        raise RsadaptError(f"{json_path}: unreadable checkpoint: {' '.join(str(exc).split())}") from None
    if not isinstance(info, dict):
        raise RsadaptError(f"{json_path}: unreadable checkpoint: not a JSON object")
    if "tensors_sha256" not in info:
        print(f"rsadapt: warning: {json_path}: checkpoint without checksums (written by an older rsadapt); "
              f"loading it unverified", file=sys.stderr)
        return info, blob
    if "json_sha256" in info and _json_digest(info) != info["json_sha256"]:
        raise RsadaptError(f"{json_path}: damaged checkpoint: its content does not match its checksum "
                           f"(modified or corrupted)")
    if len(blob) != info.get("tensors_size", len(blob)):
        raise RsadaptError(f"{weights_path}: damaged checkpoint: {len(blob)} bytes, {info['tensors_size']} were "
                           f"written (truncated?)")
    if hashlib.sha256(blob).hexdigest() != info["tensors_sha256"]:
        raise RsadaptError(f"{weights_path}: damaged checkpoint: sha256 does not match the one recorded in "
                           f"{json_path.name} (corrupted)")
    return info, blob


def list_checkpoints(run_dir: Path) -> list[int]:
    """Steps of the complete checkpoints of a run, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    steps = []
    for p in folder.iterdir():
        m = _NAME.match(p.name)
        if m and checkpoint_paths(run_dir, int(m.group(1)))[0].exists():
            steps.append(int(m.group(1)))
    return sorted(steps)


def load_checkpoint(run_dir: Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    step: int | None = None) -> dict[str, Any]:
    """Restore model, optimiser and RNG states from the newest (or the given) checkpoint; returns the
    JSON state (step, epoch, step_in_epoch, early stop, history, ...)."""
    steps = list_checkpoints(run_dir)
    if not steps:
        raise RsadaptError(f"{Path(run_dir) / 'checkpoints'}: no checkpoint to resume from")
    step = steps[-1] if step is None else step
    weights_path, json_path = checkpoint_paths(run_dir, step)
    try:
        info, blob = verify_checkpoint(run_dir, step)
    except RsadaptError as exc:
        older = [s for s in steps if s < step]
        hint = (f"; move it away to resume from step {older[-1]}" if older else "")
        raise RsadaptError(f"{exc}{hint}") from None
    try:
        tensors = st_load(blob)
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error type on a damaged header
        raise RsadaptError(f"{weights_path}: unreadable checkpoint: {' '.join(str(exc).split())}") from None
    if info.get("format") != FORMAT_VERSION:
        raise RsadaptError(f"{json_path}: checkpoint format {info.get('format')!r}, expected {FORMAT_VERSION}")
    weights = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise RsadaptError(f"{weights_path}: weights do not fit the configured model: {first}") from None
    optimizer.load_state_dict(_join_optimizer(tensors, info["optimizer"]))
    set_rng_state(tensors, info["rng"])
    return info
