"""The study config: models (zoo tags / dirs, or train configs, or an arch × train set × manner grid) and
test sets; validated up front so a typo fails in a second, not after an hour of training.

```json
{
  "models": [
    {"name": "hmsm-us3d", "model": "hmsmnet.us3d", "train_set": "us3d:…", "manner": "supervised"},
    {"name": "mine", "train": {"model": {"arch": "hmsmnet_tiny"}, "data": {"train": "synth:…"}, "manner": "unsupervised"}},
    {"grid": {"arch": ["hmsmnet_tiny"], "train_set": ["synth:…", "synth:…"], "manner": ["supervised", "unsupervised"]},
     "train": {"adapter": {"disp_range": [-16, 16], "normalization": "image"}, "epochs": 1}}
  ],
  "test_sets": ["synth:…", {"name": "JAX", "spec": "us3d:…"}, {"name": "OMA", "spec": "us3d:…?gt=0", "labels": false}],
  "train_overrides": ["max_steps=2"],
  "domains": {"us3d:…": {"city": "JAX", "sensor": "WV3"}},
  "eval": {"max_samples": 4, "d1": "d1"},
  "predict": {"distance": true, "ce": true, "max_pairs": 4}
}
```

A test set without ground truth (``"labels": false``, or, without the key, a dataset whose
``has_disparity`` is false: ``?gt=0``, a ``list:`` file without a disparity column, a folder without
``disp/``) is not evaluated: it gets the models' CE (and the domain distance) only.
"""
from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import RsadaptError
from ..model_name import split_model_name_tag
from .predicted import PredictConfig, parse_predict

TOP_KEYS = ("models", "test_sets", "train_overrides", "domains", "eval", "title", "predict")
MODEL_KEYS = ("name", "model", "train", "grid", "train_set", "manner", "arch")
GRID_KEYS = ("arch", "train_set", "manner")
EVAL_KEYS = ("max_samples", "d1")
D1_KEYS = ("d1", "d1_abs3")


@dataclass
class StudyModel:
    """One row of the tables: a ready model (``model``) or one to train (``train`` config)."""

    name: str
    arch: str
    train_set: str
    manner: str
    model: str | None = None
    train: dict[str, Any] | None = None
    label: str = ""  # the Model column: the entry's name, else the architecture


TEST_KEYS = ("name", "spec", "labels")


@dataclass
class TestSet:
    name: str
    spec: str
    labels: bool | None = None  # None: from the dataset (``has_disparity``), see :func:`dataset_has_labels`


@dataclass
class StudyConfig:
    models: list[StudyModel]
    test_sets: list[TestSet]
    train_overrides: list[str] = field(default_factory=list)
    domains: dict[str, dict[str, str]] = field(default_factory=dict)
    max_samples: int | None = None
    d1_key: str = "d1"
    title: str = "Generalization study"
    predict: PredictConfig = field(default_factory=PredictConfig)


def _unknown(d: dict, allowed, where: str) -> None:
    for key in d:
        if key not in allowed:
            raise RsadaptError(f"{where}: unknown key {key!r} (allowed: {', '.join(allowed)})")


def _card_training(spec: str) -> tuple[str, str]:
    """Training set and manner of a zoo model from its card, so its in-domain cells are marked too."""
    from .. import zoo
    from ..card import ModelCard

    try:
        card = ModelCard.load(zoo.resolve(spec) / "card.json")
    except Exception:  # noqa: BLE001 - not resolvable now: the row simply has no domain
        return "", ""
    return (card.training.data[0] if card.training.data else ""), card.training.manner


def _label(spec: str) -> str:
    """A short column/row label for a spec: ``kind:basename`` plus its options."""
    head, _, query = spec.partition("?")
    kind, _, location = head.partition(":")
    base = Path(location.rstrip("/")).name or location
    return f"{kind}:{base}" + (f"?{query}" if query else "")


def _trained_model(entry: dict, where: str) -> StudyModel:
    train = entry["train"]
    if not isinstance(train, dict):
        raise RsadaptError(f"{where}.train must be a training config object")
    arch = (train.get("model") or {}).get("arch")
    data = train.get("data") or {}
    if not arch or not data.get("train"):
        raise RsadaptError(f"{where}.train needs model.arch and data.train")
    manner = train.get("manner", "unsupervised")
    name = entry.get("name") or f"{arch} / {_label(data['train'])} / {manner}"
    return StudyModel(name=name, arch=arch, train_set=data["train"], manner=manner, train=copy.deepcopy(train),
                      label=entry.get("name") or arch)


def _expand_grid(entry: dict, where: str) -> list[StudyModel]:
    grid = entry["grid"]
    if not isinstance(grid, dict):
        raise RsadaptError(f"{where}.grid must be an object with lists arch, train_set, manner")
    _unknown(grid, GRID_KEYS, f"{where}.grid")
    for key in GRID_KEYS:
        if not isinstance(grid.get(key), list) or not grid[key] or not all(isinstance(v, str) for v in grid[key]):
            raise RsadaptError(f"{where}.grid.{key} must be a non-empty list of strings")
    base = entry.get("train", {})
    out = []
    for arch, train_set, manner in itertools.product(grid["arch"], grid["train_set"], grid["manner"]):
        cfg = copy.deepcopy(base)
        cfg.setdefault("model", {})["arch"] = arch
        cfg.setdefault("data", {})["train"] = train_set
        cfg["manner"] = manner
        out.append(_trained_model({"train": cfg}, where))
    return out


def parse_study(data: Any, where: str = "study") -> StudyConfig:
    if not isinstance(data, dict):
        raise RsadaptError(f"{where}: expected a JSON object")
    _unknown(data, TOP_KEYS, where)
    models_in = data.get("models")
    if not isinstance(models_in, list) or not models_in:
        raise RsadaptError(f"{where}: 'models' must be a non-empty list")
    models: list[StudyModel] = []
    for i, entry in enumerate(models_in):
        w = f"{where}: models[{i}]"
        if not isinstance(entry, dict):
            raise RsadaptError(f"{w} must be an object")
        _unknown(entry, MODEL_KEYS, w)
        kinds = {k for k in ("model", "train", "grid") if k in entry}
        if kinds not in ({"model"}, {"train"}, {"grid", "train"}, {"grid"}):
            raise RsadaptError(f"{w} needs exactly one of 'model' (zoo tag / dir) or 'train' (config) "
                               f"(with an optional 'grid')")
        if "grid" in entry:
            models += _expand_grid(entry, w)
        elif "train" in entry:
            models.append(_trained_model(entry, w))
        else:
            spec = entry["model"]
            if not isinstance(spec, str) or not spec:
                raise RsadaptError(f"{w}.model must be a zoo tag or a model directory")
            card_set, card_manner = _card_training(spec)
            models.append(StudyModel(name=entry.get("name") or spec, arch=entry.get("arch", split_model_name_tag(spec)[0]),
                                     train_set=entry.get("train_set", card_set),
                                     manner=entry.get("manner", card_manner),
                                     model=spec, label=entry.get("name") or spec))
    names = [m.name for m in models]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup:
        raise RsadaptError(f"{where}: two models are named {dup!r}; give them distinct 'name's")
    tests_in = data.get("test_sets")
    if not isinstance(tests_in, list) or not tests_in:
        raise RsadaptError(f"{where}: 'test_sets' must be a non-empty list of specs or {{name, spec}} objects")
    tests = []
    for i, t in enumerate(tests_in):
        if isinstance(t, str):
            tests.append(TestSet(_label(t), t))
        elif isinstance(t, dict) and set(t) <= set(TEST_KEYS) and isinstance(t.get("spec"), str):
            labels = t.get("labels")
            if labels is not None and not isinstance(labels, bool):
                raise RsadaptError(f"{where}: test_sets[{i}].labels must be true or false, got {labels!r}")
            tests.append(TestSet(str(t.get("name") or _label(t["spec"])), t["spec"], labels))
        else:
            raise RsadaptError(f"{where}: test_sets[{i}] must be a spec string or {{\"name\", \"spec\"[, \"labels\"]}}")
    if len({t.name for t in tests}) != len(tests):
        raise RsadaptError(f"{where}: test set names must be distinct, got {[t.name for t in tests]}")
    overrides = data.get("train_overrides", [])
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise RsadaptError(f"{where}: train_overrides must be a list of 'key=value' strings")
    domains = data.get("domains", {})
    if not isinstance(domains, dict) or not all(isinstance(v, dict) and set(v) == {"city", "sensor"}
                                                for v in domains.values()):
        raise RsadaptError(f"{where}: domains must map a spec or test name to {{\"city\", \"sensor\"}}")
    ev = data.get("eval", {})
    if not isinstance(ev, dict):
        raise RsadaptError(f"{where}: eval must be an object")
    _unknown(ev, EVAL_KEYS, f"{where}: eval")
    d1_key = ev.get("d1", "d1")
    if d1_key not in D1_KEYS:
        raise RsadaptError(f"{where}: eval.d1 {d1_key!r} not one of {', '.join(D1_KEYS)}")
    max_samples = ev.get("max_samples")
    if max_samples is not None and (not isinstance(max_samples, int) or max_samples < 1):
        raise RsadaptError(f"{where}: eval.max_samples must be a positive integer, got {max_samples!r}")
    predict = parse_predict(data.get("predict"), where)
    return StudyConfig(models, tests, overrides, domains, max_samples, d1_key, str(data.get("title", "Generalization study")),
                       predict)


def dataset_has_labels(spec: str) -> bool:
    """Whether the dataset ``spec`` opens to has ground truth: its ``has_disparity`` (False with ``?gt=0``, for a
    ``list:`` file without a disparity column, a ``folder:`` without ``disp/``, US3D tiles without ``_DSP``);
    a plugin dataset without the attribute is asked through its first sample (a ``"disp"`` key)."""
    from ..api import load_dataset

    dataset = load_dataset(spec)
    has = getattr(dataset, "has_disparity", None)
    if has is None:
        has = len(dataset) > 0 and "disp" in dataset[0]
    return bool(has)


def resolve_labels(cfg: StudyConfig) -> None:
    """Set every test set's ``labels`` (absent: from :func:`dataset_has_labels`). ``"labels": true`` on a set
    without ground truth is an error, as is a set without labels when nothing label-free is measured; run
    before any training or evaluation."""
    for t in cfg.test_sets:
        if t.labels is not False:
            found = dataset_has_labels(t.spec)
            if t.labels and not found:
                raise RsadaptError(f"study: test set {t.name!r} says \"labels\": true, but {t.spec} has no ground "
                                   f"truth (no disparity files, or gt=0); set \"labels\": false or drop the key")
            t.labels = found
        if not t.labels and not cfg.predict.enabled:
            raise RsadaptError(f"study: test set {t.name!r} ({t.spec}) has no labels and \"predict\" is off: nothing "
                               f"would be measured on it; enable predict.ce or remove the set")


def load_study(path) -> StudyConfig:
    from ..jsonfile import read_json

    return parse_study(read_json(path, "study config"), where=str(path))
