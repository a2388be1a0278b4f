"""The training config: a schema with defaults and docs, validation, dotted overrides, presets and a hash.

A config is plain JSON. :func:`resolve_config` merges it over the defaults of :data:`SCHEMA`, applies
``--set key=value`` overrides, fills in the optimiser preset and the early-stop criterion, and checks
every key and type; an unknown key or a wrong type is a one-line :class:`RsadaptError` naming the
dotted key and the value. The resolved dict is what a run writes to ``RUN_DIR/config.json`` and what
:func:`config_hash` identifies runs by (the study reuses runs through it).
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
from typing import Any

from ..errors import RsadaptError
from ..losses import MANNERS

NoneType = type(None)
CRITERIA = ("consistency", "val_loss", "none")

# Adam settings of the study: fine-tuning from a pretrained model at a fixed 1e-6; from scratch 1e-4
# halved every 5 epochs, never below 1e-7.
OPTIM_PRESETS: dict[str, dict[str, Any]] = {
    "finetune": {"lr": 1e-6, "betas": [0.9, 0.999], "weight_decay": 0.0, "schedule": "constant",
                 "step_size": 5, "gamma": 1.0, "min_lr": 0.0},
    "scratch": {"lr": 1e-4, "betas": [0.9, 0.999], "weight_decay": 0.0, "schedule": "step",
                "step_size": 5, "gamma": 0.5, "min_lr": 1e-7},
    "custom": {"lr": 1e-4, "betas": [0.9, 0.999], "weight_decay": 0.0, "schedule": "constant",
               "step_size": 5, "gamma": 0.5, "min_lr": 0.0},
}

# A leaf is (type or tuple of types, default, doc[, allowed values]). A nested dict is a section.
# ``dict`` leaves are free-form (their content is checked by whoever consumes them).
SCHEMA: dict[str, Any] = {
    "model": {
        "arch": (str, None, "architecture name (rsadapt models), zoo tag (arch.tag) or local model dir"),
        "kwargs": (dict, {}, "keyword arguments of the architecture factory"),
        "pretrained": (bool, True, "load the weights of a zoo tag / local dir (ignored for a bare arch)"),
        "freeze_bn": (bool, False, "keep batch-norm statistics fixed while training (small-batch fine-tuning)"),
    },
    "adapter": {
        "disp_range": ((list, NoneType), None, "[dmin, dmax) in full-resolution px; null: the arch default "
                                                "or the zoo card's range"),
        "stats": ((str, NoneType), None, "band statistics JSON for normalization='dataset'; null: computed "
                                         "by the adapter / taken from the card"),
        "normalization": ((str, NoneType), None, "dataset | image | imagenet | none; null: adapter default "
                                                 "or the card's"),
    },
    "data": {
        "train": (str, None, "training dataset spec (kind:location?options)"),
        "val": ((str, NoneType), None, "validation spec for the early stop; null: the training set "
                                       "without augmentation (CE needs no ground truth)"),
        "test": (list, [], "dataset specs evaluated on the final model and recorded in the card"),
        "crop": ((list, NoneType), [512, 512], "random training crop [h, w]; null: whole samples"),
        "batch_size": (int, 1, "per-process batch size (global batch = batch_size x world size)"),
        "flip": (bool, False, "random horizontal flip with view swap (HorizontalFlipSwap)"),
        "jitter": (bool, False, "photometric jitter (PhotometricJitter)"),
        "num_workers": (int, 0, "DataLoader worker processes"),
        "val_max_samples": ((int, NoneType), None, "evaluate at most this many validation samples"),
        "val_batch_size": (int, 1, "validation batch size"),
    },
    "manner": (str, "unsupervised", "training manner", MANNERS),
    "loss": (dict, {}, "keyword arguments of rsadapt.losses.build_loss"),
    "optim": {
        "preset": (str, "finetune", "finetune (Adam 1e-6) | scratch (Adam 1e-4 halved every 5 epochs, "
                                    ">= 1e-7) | custom", tuple(OPTIM_PRESETS)),
        "lr": ((float, NoneType), None, "initial learning rate; null: the preset's"),
        "betas": ((list, NoneType), None, "Adam betas; null: the preset's"),
        "weight_decay": ((float, NoneType), None, "L2 weight decay; null: the preset's"),
        "schedule": ((str, NoneType), None, "step | constant; null: the preset's", ("step", "constant", None)),
        "step_size": ((int, NoneType), None, "epochs between decays (schedule=step)"),
        "gamma": ((float, NoneType), None, "decay factor (schedule=step)"),
        "min_lr": ((float, NoneType), None, "lower bound of the decayed learning rate"),
        "grad_clip": ((float, NoneType), None, "clip the global gradient norm to this value"),
    },
    "epochs": (int, 10, "maximum number of epochs"),
    "steps_per_epoch": ((int, NoneType), None, "optimiser steps per epoch; null: one pass over the training set"),
    "max_steps": ((int, NoneType), None, "stop after this many optimiser steps in total"),
    "seed": (int, 0, "seeds torch/numpy/python RNGs, the data order and the augmentations"),
    "device": (str, "auto", "auto | cpu | cuda", ("auto", "cpu", "cuda")),
    "amp": (bool, False, "bfloat16 autocast (GPU only; ignored on CPU)"),
    "early_stop": {
        "criterion": ((str, NoneType), None, "consistency | val_loss | none; null: consistency for the "
                                             "unsupervised manners, val_loss for supervised", CRITERIA + (None,)),
        "patience": (int, 0, "evaluations without improvement tolerated; 0 stops at the first rise"),
        "min_delta": (float, 0.0, "an improvement must lower the criterion by more than this"),
        "every_steps": ((int, NoneType), None, "evaluate every N steps; null: after each epoch"),
        "eval_at_start": (bool, True, "evaluate the initial model (step 0): the baseline of the stop"),
    },
    "checkpoint": {
        "every_steps": ((int, NoneType), None, "checkpoint every N steps; null: after each epoch"),
        "keep_last": (int, 2, "number of step checkpoints kept"),
    },
    "ddp": {
        "find_unused_parameters": (bool, False, "for networks with parameters a training forward leaves unused "
                                                "(costs a graph traversal per step)"),
    },
    "log": {
        "quiet": (bool, False, "no progress bars"),
        "curves": (bool, True, "write curves.png"),
    },
}

_POSITIVE = {"data.batch_size", "data.val_batch_size", "epochs", "steps_per_epoch", "max_steps",
             "data.val_max_samples", "optim.step_size", "early_stop.every_steps", "checkpoint.every_steps",
             "checkpoint.keep_last"}
_NON_NEGATIVE = {"data.num_workers", "early_stop.patience", "early_stop.min_delta", "optim.lr",
                 "optim.weight_decay", "optim.min_lr", "optim.gamma", "optim.grad_clip"}
_REQUIRED = ("model.arch", "data.train")
# Integer keys with a range of their own; every other integer must fit the int64 torch and numpy count in.
# The seed seeds torch, numpy and the data order (seed + epoch x stride): kept to 32 bits.
_INT_RANGES = {"seed": (0, 2 ** 32 - 1)}
_INT64_MAX = 2 ** 63 - 1
# Deepest nesting of lists / objects in a config or a --set value (the schema needs 3; free-form
# dicts such as loss and model.kwargs a few more): deeper is refused before anything recurses into it.
MAX_DEPTH = 32


def defaults() -> dict[str, Any]:
    """The default config (a fresh copy)."""
    def walk(section):
        return {k: walk(v) if isinstance(v, dict) else copy.deepcopy(v[1]) for k, v in section.items()}
    return walk(SCHEMA)


def describe() -> list[tuple[str, str, Any, str]]:
    """(dotted key, type names, default, doc) for every leaf, for ``rsadapt train --help-config``."""
    rows = []

    def walk(section, prefix):
        for key, spec in section.items():
            if isinstance(spec, dict):
                walk(spec, f"{prefix}{key}.")
            else:
                types = spec[0] if isinstance(spec[0], tuple) else (spec[0],)
                rows.append((prefix + key, "|".join("null" if t is NoneType else t.__name__ for t in types),
                             spec[1], spec[2]))
    walk(SCHEMA, "")
    return rows


def _type_ok(value: Any, types: tuple) -> bool:
    if isinstance(value, bool):
        return bool in types
    if isinstance(value, int) and float in types and int not in types:
        return True
    return isinstance(value, types)


def _non_finite(value: Any, key: str) -> tuple[str, float] | None:
    """``(dotted key, value)`` of the first NaN / ±Infinity inside ``value`` (lists and objects walked)."""
    if isinstance(value, float) and not math.isfinite(value):
        return key, value
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for k, v in items:
        found = _non_finite(v, f"{key}.{k}" if isinstance(value, dict) else f"{key}[{k}]")
        if found:
            return found
    return None


def _check_leaf(key: str, value: Any, spec: tuple) -> Any:
    bad = _non_finite(value, key)
    if bad:  # JSON files and --set accept NaN / Infinity; no config value may be one
        raise RsadaptError(f"config: {bad[0]} must be a finite number, got {json.dumps(bad[1], allow_nan=True)}")
    types = spec[0] if isinstance(spec[0], tuple) else (spec[0],)
    if not _type_ok(value, types):
        names = " or ".join("null" if t is NoneType else t.__name__ for t in types)
        raise RsadaptError(f"config: {key} must be {names}, got {json.dumps(value)}")
    if float in types and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if len(spec) > 3 and value not in spec[3]:
        allowed = ", ".join("null" if c is None else str(c) for c in spec[3])
        raise RsadaptError(f"config: {key} must be one of {allowed}, got {json.dumps(value)}")
    if isinstance(value, int) and not isinstance(value, bool):
        low, high = _INT_RANGES.get(key, (-_INT64_MAX - 1, _INT64_MAX))
        if not low <= value <= high:
            raise RsadaptError(f"config: {key} must be an integer in [{low}, {high}], got {_short(value)}")
    if value is not None and key in _POSITIVE and value <= 0:
        raise RsadaptError(f"config: {key} must be > 0, got {json.dumps(value)}")
    if value is not None and key in _NON_NEGATIVE and value < 0:
        raise RsadaptError(f"config: {key} must be >= 0, got {json.dumps(value)}")
    return value


def _short(value: Any, limit: int = 60) -> str:
    text = json.dumps(value, allow_nan=True)
    return text if len(text) <= limit else text[:limit] + "…"


def _too_deep(value: Any, limit: int = MAX_DEPTH) -> str | None:
    """The dotted path (its first components) to the first list / object nested deeper than ``limit``
    levels in ``value``, else None. Iterative, and it never goes below ``limit`` + 1 levels: a value too
    deep for Python's recursion is found too."""
    stack: list[tuple[Any, tuple]] = [(value, ())]
    while stack:
        node, path = stack.pop()
        if len(path) >= limit:
            shown = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in path[:3]).lstrip(".")
            return shown + (".…" if len(path) > 3 else "")
        items = node.items() if isinstance(node, dict) else enumerate(node)
        stack.extend((v, path + (k,)) for k, v in items if isinstance(v, (dict, list)))
    return None


def _merge(user: Any, section: dict, prefix: str, out: dict) -> None:
    if not isinstance(user, dict):
        raise RsadaptError(f"config: {prefix.rstrip('.') or 'config'} must be an object, got {json.dumps(user)}")
    for key, value in user.items():
        dotted = prefix + key
        if key not in section:
            raise RsadaptError(f"config: unknown key {dotted!r} (allowed in {prefix.rstrip('.') or 'config'}: "
                               f"{', '.join(section)})")
        spec = section[key]
        if isinstance(spec, dict):
            _merge(value, spec, dotted + ".", out[key])
        else:
            out[key] = _check_leaf(dotted, copy.deepcopy(value), spec)


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"optim.lr=1e-4"`` → (["optim", "lr"], 1e-4): the value is JSON, or a plain string if not JSON."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise RsadaptError(f"--set {item!r}: expected key=value (e.g. optim.lr=1e-4)")
    too_deep = False
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    except RecursionError:  # nested deeper than the parser recurses
        value, too_deep = None, True
    if too_deep or isinstance(value, (dict, list)) and _too_deep(value) is not None:
        shown = raw[:20] + ("…" if len(raw) > 20 else "")
        raise RsadaptError(f"--set {key}={shown}: the value nests lists / objects more than {MAX_DEPTH} levels deep")
    return key.split("."), value


def _apply_override(config: dict, path: list[str], value: Any) -> None:
    """Set a dotted key in a *user* config; free dict leaves (loss, model.kwargs) accept sub-keys."""
    section: Any = SCHEMA
    node = config
    for i, part in enumerate(path):
        dotted = ".".join(path[: i + 1])
        if isinstance(section, dict) and part not in section:
            raise RsadaptError(f"--set: unknown key {dotted!r}")
        spec = section[part] if isinstance(section, dict) else None
        last = i == len(path) - 1
        if last:
            node[part] = value
            return
        if isinstance(spec, dict):
            section = spec
        elif spec is not None and spec[0] is dict:
            section = None  # inside a free-form dict: any key
        elif spec is None:
            pass
        else:
            raise RsadaptError(f"--set: {dotted!r} is not a section, cannot set {'.'.join(path)!r}")
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            raise RsadaptError(f"--set: {dotted!r} is {json.dumps(child)}, not an object")
        node = child


def _check_pair(key: str, value: Any, kind: type, *, increasing: bool, positive: bool) -> None:
    ok = (isinstance(value, list) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
    if ok and kind is int:
        ok = all(float(v).is_integer() for v in value)
    if ok and increasing:
        ok = value[0] < value[1]
    if ok and positive:
        ok = all(v > 0 for v in value)
    if not ok:
        what = {"data.crop": "[h, w] positive integers", "adapter.disp_range": "[dmin, dmax] integers with dmin < dmax",
                "optim.betas": "[beta1, beta2] in [0, 1)"}[key]
        raise RsadaptError(f"config: {key} must be {what}, got {json.dumps(value)}")


def resolve_config(user_config: dict, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """Validate ``user_config`` (plus ``--set`` overrides) and return the complete resolved config."""
    deep = _too_deep(user_config) if isinstance(user_config, (dict, list)) else None
    if deep is not None:  # before deepcopy and the checks recurse into it
        raise RsadaptError(f"config: {deep.lstrip('.') or 'the config'} nests lists / objects more than "
                           f"{MAX_DEPTH} levels deep")
    user = copy.deepcopy(user_config) if user_config is not None else {}
    if not isinstance(user, dict):
        raise RsadaptError(f"config: expected a JSON object, got {json.dumps(user)}")
    for item in overrides or ():
        path, value = parse_override(item)
        _apply_override(user, path, value)
    resolved = defaults()
    _merge(user, SCHEMA, "", resolved)

    for key in _REQUIRED:
        section, leaf = key.split(".")
        if not resolved[section][leaf]:
            raise RsadaptError(f"config: {key} is required")
    data = resolved["data"]
    if not all(isinstance(s, str) and s for s in data["test"]):
        raise RsadaptError(f"config: data.test must be a list of dataset specs, got {json.dumps(data['test'])}")
    if data["crop"] is not None:
        _check_pair("data.crop", data["crop"], int, increasing=False, positive=True)
        data["crop"] = [int(v) for v in data["crop"]]
    dr = resolved["adapter"]["disp_range"]
    if dr is not None:
        _check_pair("adapter.disp_range", dr, int, increasing=True, positive=False)
        resolved["adapter"]["disp_range"] = [int(v) for v in dr]

    optim = resolved["optim"]
    preset = OPTIM_PRESETS[optim["preset"]]
    for key, value in preset.items():
        if optim[key] is None:
            optim[key] = copy.deepcopy(value)
    _check_pair("optim.betas", optim["betas"], float, increasing=False, positive=False)
    if not all(0 <= b < 1 for b in optim["betas"]):
        _check_pair("optim.betas", None, float, increasing=False, positive=False)
    optim["betas"] = [float(b) for b in optim["betas"]]

    stop = resolved["early_stop"]
    if stop["criterion"] is None:
        stop["criterion"] = "val_loss" if resolved["manner"] == "supervised" else "consistency"
    return resolved


def config_hash(resolved: dict) -> str:
    """A short stable identifier of a resolved config (sha256 of its canonical JSON, 16 hex digits)."""
    canonical = json.dumps(resolved, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:16]


def load_config_file(path) -> dict:
    """Read a JSON config file; errors name the file."""
    from ..jsonfile import read_json

    return read_json(path, "config", require_object=True)
