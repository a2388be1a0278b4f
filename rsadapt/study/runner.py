"""``run_study``: train what is missing (runs reused by config hash), evaluate every model on every test
set (results cached per model and test set), write the tables and the scatter plot.

Layout of ``OUT``: ``runs/<config_hash>/`` (one training run each, ``final/`` is the model),
``evals/<model key>/<test>.json`` (and ``<test>.ce.json``: the CE of the predicted-vs-actual columns),
``study.md``, ``study.csv``, ``study_scatter.png``, ``study.json``. A test set without ground truth is not
evaluated (no ``<test>.json``): its CE is all it gets.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Callable

from ..errors import RsadaptError
from ..model_name import local_dir
from .config import StudyConfig, StudyModel, load_study, parse_study, resolve_labels
from .predicted import distances, markdown_ce, markdown_predicted, model_ce, predicted_table
from .tables import Row, build_table, csv_table, markdown_table, scatter_plot, scatter_points


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_.") or "x"


def _domains_of_spec(spec: str, overrides: dict, name: str = "") -> set[tuple[str, str]]:
    for key in (spec, name):
        if key and key in overrides:
            return {(overrides[key]["city"], overrides[key]["sensor"])}
    from ..api import load_dataset

    dataset = load_dataset(spec)
    return set(dataset.domains()) if hasattr(dataset, "domains") else set()


def study_domains(cfg: StudyConfig) -> dict[tuple[str, str], bool]:
    """(model name, test name) → True when the train and test sets share a (city, sensor) domain."""
    test_domains = {t.name: _domains_of_spec(t.spec, cfg.domains, t.name) for t in cfg.test_sets}
    out = {}
    for m in cfg.models:
        if not m.train_set:
            train = set()
        elif m.train is None and m.train_set not in cfg.domains and ":" not in m.train_set:
            train = set()  # a zoo model's free-text training label: no domain to compare
        else:
            train = _domains_of_spec(m.train_set, cfg.domains)
        for t in cfg.test_sets:
            out[(m.name, t.name)] = bool(train & test_domains[t.name])
    return out


def train_or_reuse(model: StudyModel, cfg: StudyConfig, runs_dir: Path, *, quiet: bool = True,
                   train_fn: Callable | None = None) -> tuple[str, Path]:
    """``(config_hash, final model dir)`` of a train-config row, training it only when not yet done."""
    from ..train import config_hash, resolve_config

    resolved = resolve_config(model.train, list(cfg.train_overrides))
    digest = config_hash(resolved)
    run_dir = runs_dir / digest
    final = run_dir / "final"
    if (final / "card.json").is_file():
        return digest, final
    if train_fn is None:
        from ..train import run_training as train_fn
    resume = run_dir.is_dir() and any(run_dir.iterdir())
    result = train_fn(resolved, run_dir, resume=resume, quiet=quiet)
    final = Path(result.final_dir) if getattr(result, "final_dir", None) else final
    if not (final / "card.json").is_file():
        raise RsadaptError(f"training of {model.name!r} ({run_dir}) ended without a final model")
    return digest, final


def _eval_cached(model_spec: str, key: str, cfg: StudyConfig, evals_dir: Path, *, quiet: bool) -> dict[str, dict]:
    """Per test set name: the evaluation (labelled sets only) plus, with ``predict.ce``, the CE (every set)."""
    from ..evaluate import evaluate, json_ready
    from ..resolver import resolve_model

    out, todo = {}, []
    for t in cfg.test_sets:
        if t.labels is False:  # no ground truth: no evaluation, the CE below is all it gets
            continue
        cache = evals_dir / key / f"{_safe(t.name)}.json"
        if cache.is_file():
            cached = json.loads(cache.read_text())
            if cached.get("spec") == t.spec and cached.get("max_samples") == cfg.max_samples:
                out[t.name] = cached["result"]
                continue
        todo.append(t)
    model = None
    if todo:
        model = resolve_model(model_spec)
        result = evaluate(model, [t.spec for t in todo], max_samples=cfg.max_samples, progress=not quiet)
        for t in todo:
            entry = json_ready(result["datasets"][t.spec])
            cache = evals_dir / key / f"{_safe(t.name)}.json"
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps({"spec": t.spec, "max_samples": cfg.max_samples, "result": entry}, indent=1))
            out[t.name] = entry
    if cfg.predict.ce:
        loaded: dict[Any, Any] = {"native": model}

        def get_model(bands: int, bits: int):  # loaded once, and only when some CE is not cached for these settings
            if loaded["native"] is None:
                loaded["native"] = resolve_model(model_spec)
            if bands == loaded["native"].in_chans:
                return loaded["native"]
            if (bands, bits) not in loaded:  # another band count (1-band 16-bit GF-7 pairs for a 3-band model):
                loaded[(bands, bits)] = resolve_model(model_spec, in_chans=bands, bit_depth=bits)  # refit, as recommend
            return loaded[(bands, bits)]

        for t in cfg.test_sets:
            cache = evals_dir / key / f"{_safe(t.name)}.ce.json"
            out[t.name] = {**out.get(t.name, {}), "ce": model_ce(get_model, t.spec, cache, cfg.predict.max_pairs)}
    return out


def write_outputs(cfg: StudyConfig, results: dict[tuple[str, str], dict], in_domain: dict[tuple[str, str], bool],
                  out_dir: Path) -> dict[str, Any]:
    """Tables (Markdown, CSV), scatter plot and a JSON summary from results keyed by (model, test)."""
    rows = [Row(m.name, m.arch, m.train_set, m.manner, m.label) for m in cfg.models]
    tests = [t.name for t in cfg.test_sets]
    unlabelled = {t.name for t in cfg.test_sets if t.labels is False}
    table = build_table(rows, tests, results, in_domain, cfg.d1_key, unlabelled=unlabelled)
    out_dir.mkdir(parents=True, exist_ok=True)
    markdown = markdown_table(rows, tests, table, title=cfg.title, d1_key=cfg.d1_key)
    csv_text = csv_table(rows, tests, table)
    predicted, agreement = [], {}
    if cfg.predict.enabled:
        dist = distances(cfg, cfg.predict) if cfg.predict.distance else {}
        ce = {k: v["ce"] for k, v in results.items() if cfg.predict.ce and v.get("ce") is not None}
        predicted, agreement = predicted_table(cfg, results, dist, ce)
        markdown += "\n" + markdown_predicted(cfg, predicted, agreement)
        if ce:  # the label-free number of every test set, labelled or not
            markdown += "\n" + markdown_ce(cfg, predicted)
        csv_text = _csv_with_predicted(csv_text, cfg, predicted)
    (out_dir / "study.md").write_text(markdown)
    (out_dir / "study.csv").write_text(csv_text)
    points = scatter_points(rows, tests, table)
    plot = scatter_plot(points, out_dir / "study_scatter.png", title=cfg.title)
    # the cells: EPE / D1 of the labelled sets (rank 1 / 2: best / second), CE of every set (rank among the models)
    cells = [{"model": r, "test": t, "metric": k, "value": c.value, "in_domain": c.in_domain, "rank": c.rank}
             for (r, t, k), c in table.items() if c.labelled]
    cells += [{"model": p["model"], "test": p["test"], "metric": "ce", "value": p["ce"],
               "in_domain": bool(in_domain.get((p["model"], p["test"]), False)), "rank": p["ce_rank"]}
              for p in predicted if p["ce"] is not None]
    summary = {"title": cfg.title, "tests": {t.name: t.spec for t in cfg.test_sets},
               "labels": {t.name: t.labels for t in cfg.test_sets},
               "models": [{"name": m.name, "arch": m.arch, "train_set": m.train_set, "manner": m.manner,
                           "model": m.model} for m in cfg.models],
               "cells": cells,
               "scatter": points, "predicted": predicted, "agreement": agreement, "files": {"markdown": str(out_dir / "study.md"), "csv": str(out_dir / "study.csv"),
                                            "scatter": str(plot) if plot else None}}
    from ..evaluate import json_ready

    (out_dir / "study.json").write_text(json.dumps(json_ready(summary), indent=1) + "\n")
    return summary


def _csv_with_predicted(text: str, cfg: StudyConfig, predicted: list[dict]) -> str:
    """The table's CSV with, per test set, distance / CE / their ranks / the EPE rank appended to each row."""
    import csv
    import io

    by = {(r["model"], r["test"]): r for r in predicted}
    keys = ("distance", "ce", "distance_rank", "ce_rank", "epe_rank")
    rows = list(csv.reader(io.StringIO(text)))
    rows[0] += [f"{t.name} {k}" for t in cfg.test_sets for k in keys]
    for row, m in zip(rows[1:], cfg.models):
        for t in cfg.test_sets:
            r = by[(m.name, t.name)]
            row += ["" if r[k] is None else (repr(float(r[k])) if k in ("distance", "ce") else str(r[k])) for k in keys]
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


def run_study(config, out_dir, *, results: dict[tuple[str, str], dict] | None = None,
              in_domain: dict[tuple[str, str], bool] | None = None, quiet: bool = True,
              train_fn: Callable | None = None) -> dict[str, Any]:
    """Run a study (a config dict, a :class:`StudyConfig` or a JSON path) into ``out_dir``.

    ``results`` (keyed by (model name, test name), each a dict with at least ``epe`` and ``d1``, or ``ce`` alone
    for a test set without labels) and ``in_domain`` replace training + evaluation and the domain lookup: tables
    from precomputed numbers (a test set's ``labels`` is then what the config says, nothing is opened for it).
    """
    cfg = config if isinstance(config, StudyConfig) else (
        load_study(config) if isinstance(config, (str, Path)) else parse_study(config))
    out_dir = Path(out_dir)
    if results is None:  # a "labels": true set without ground truth fails here, before anything runs
        resolve_labels(cfg)
    if in_domain is None:
        in_domain = study_domains(cfg)
    if results is None:
        results = {}
        for m in cfg.models:
            if m.train is not None:
                digest, final = train_or_reuse(m, cfg, out_dir / "runs", quiet=quiet, train_fn=train_fn)
                m.model = local_dir(final)
                key = digest
            else:
                key = _safe(m.model)
            for test, entry in _eval_cached(m.model, key, cfg, out_dir / "evals", quiet=quiet).items():
                results[(m.name, test)] = entry
    return write_outputs(cfg, results, in_domain, out_dir)
