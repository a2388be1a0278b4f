"""The study's predicted-vs-actual columns: for every model × test set, what ``rsadapt recommend`` would
have said without the test set's ground truth — the domain distance between the model's training set and
the test set, and the model's left-right consistency CE on the test set — next to the rank the EPE gave,
and per test set the rank agreement (Spearman, pairwise) of each prediction with the EPE.

Config (``"predict"`` in the study JSON): ``false`` to leave them out, or
``{"distance": true, "ce": true, "max_pairs": 4}`` (the defaults).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import RsadaptError

PREDICT_KEYS = ("distance", "ce", "max_pairs")


@dataclass
class PredictConfig:
    distance: bool = True
    ce: bool = True
    max_pairs: int = 4

    @property
    def enabled(self) -> bool:
        return self.distance or self.ce


def parse_predict(value: Any, where: str) -> PredictConfig:
    if value is None or value is True:
        return PredictConfig()
    if value is False:
        return PredictConfig(False, False)
    if not isinstance(value, dict):
        raise RsadaptError(f"{where}: predict must be true, false or an object with {', '.join(PREDICT_KEYS)}")
    for key in value:
        if key not in PREDICT_KEYS:
            raise RsadaptError(f"{where}: predict: unknown key {key!r} (allowed: {', '.join(PREDICT_KEYS)})")
    for key in ("distance", "ce"):
        if not isinstance(value.get(key, True), bool):
            raise RsadaptError(f"{where}: predict.{key} must be true or false, got {value[key]!r}")
    pairs = value.get("max_pairs", 4)
    if not isinstance(pairs, int) or isinstance(pairs, bool) or pairs < 1:
        raise RsadaptError(f"{where}: predict.max_pairs must be a positive integer, got {pairs!r}")
    return PredictConfig(value.get("distance", True), value.get("ce", True), pairs)


def model_ce(get_model, spec: str, cache: Path, max_pairs: int) -> float:
    """CE on the test set ``spec`` (first ``max_pairs`` pairs, whole images; :func:`rsadapt.recommend.model_scores`)
    of the model ``get_model(bands, bit_depth)`` returns for the pairs' band count and bit depth (called only
    when ``cache`` does not hold this spec and pair count), cached in ``cache``."""
    from ..errors import RsadaptError
    from ..jsonfile import read_json
    from ..utils import atomic_write_text

    if cache.is_file():
        try:
            cached = read_json(cache, require_object=True)
        except RsadaptError:  # a damaged cache is recomputed
            cached = {}
        if cached.get("spec") == spec and cached.get("max_pairs") == max_pairs and "ce" in cached:
            return float(cached["ce"])
    from ..api import load_dataset
    from ..recommend import model_scores
    from ..recommend.scores import target_pairs

    dataset = load_dataset(spec, gt=False)
    pairs = target_pairs(dataset, max_pairs=max_pairs, crop=None)
    ce = model_scores(get_model(int(pairs[0][0].shape[0]), int(pairs[0][2])), dataset, pairs=pairs)["ce"]
    cache.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(cache, json.dumps({"spec": spec, "max_pairs": max_pairs, "ce": ce}))
    return ce


def distances(cfg, pc: PredictConfig) -> dict[tuple[str, str], float]:
    """(model name, test name) → domain distance of the model's training set to the test set, where the
    training set is a dataset spec that opens here."""
    from ..recommend import domain_distance, profile_dataset
    from ..recommend.encoder import build_encoder

    encoder = build_encoder("auto")
    profiles: dict[str, Any] = {}

    def profile(spec: str):
        if spec not in profiles:
            try:
                profiles[spec] = profile_dataset(spec, max_pairs=pc.max_pairs, encoder=encoder)
            except RsadaptError:  # a zoo card's training label need not be a spec that opens here
                profiles[spec] = None
        return profiles[spec]

    out = {}
    for m in cfg.models:
        train = profile(m.train_set) if m.train_set and ":" in m.train_set else None
        for t in cfg.test_sets:
            test = profile(t.spec)
            if train is not None and test is not None:
                out[(m.name, t.name)] = domain_distance(test, train)["total"]
    return out


def _ranks(values: dict[str, float]) -> dict[str, int]:
    finite = sorted((v, k) for k, v in values.items() if v is not None and math.isfinite(v))
    return {k: i for i, (_, k) in enumerate(finite, 1)}


def predicted_table(cfg, results: dict, dist: dict, ce: dict) -> tuple[list[dict], dict[str, dict]]:
    """Rows (model, test, distance, ce, epe, their ranks within the test set) and per test set the rank
    agreement of distance and CE with the EPE."""
    from ..recommend import pairwise_agreement, spearman

    rows, agreement = [], {}
    for t in cfg.test_sets:
        names = [m.name for m in cfg.models]
        epe = {n: (results.get((n, t.name)) or {}).get("epe") for n in names}
        d = {n: dist.get((n, t.name)) for n in names}
        c = {n: ce.get((n, t.name)) for n in names}
        re, rd, rc = _ranks(epe), _ranks(d), _ranks(c)
        for n in names:
            rows.append({"model": n, "test": t.name, "distance": d[n], "ce": c[n], "epe": epe[n],
                         "distance_rank": rd.get(n), "ce_rank": rc.get(n), "epe_rank": re.get(n)})
        if t.labels is False:  # no ground truth: nothing to agree with (its CE / distance are still in the rows)
            continue
        entry = {}
        for key, pred in (("distance", d), ("ce", c)):
            both = [n for n in names if pred[n] is not None and epe[n] is not None
                    and math.isfinite(pred[n]) and math.isfinite(epe[n])]
            if len(both) >= 2:
                xs, ys = [pred[n] for n in both], [epe[n] for n in both]
                entry[key] = {"spearman": spearman(xs, ys), "pairwise_agreement": pairwise_agreement(xs, ys),
                              "n": len(both)}
        agreement[t.name] = entry
    return rows, agreement


def _cell(value, rank, fmt: str) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:{fmt}} ({rank})" if rank else f"{value:{fmt}}"


def markdown_predicted(cfg, rows: list[dict], agreement: dict[str, dict]) -> str:
    tests = [t.name for t in cfg.test_sets]
    by = {(r["model"], r["test"]): r for r in rows}
    head = ["Model"] + [f"{t.replace('|', '/')} {c}" for t in tests for c in ("distance (rank)", "CE px (rank)",
                                                                                  "EPE rank")]
    lines = ["## Predicted vs actual", "",
             "What `rsadapt recommend` predicts without the test set's ground truth: the domain distance of the "
             "model's training set to the test set, and the model's CE on it (lower is better, rank in "
             "parentheses), beside the rank of the measured EPE.", "",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * (3 * len(tests))]
    for m in cfg.models:
        cells = []
        for t in tests:
            r = by[(m.name, t)]
            cells += [_cell(r["distance"], r["distance_rank"], ".3f"), _cell(r["ce"], r["ce_rank"], ".3f"),
                      str(r["epe_rank"]) if r["epe_rank"] else "—"]
        lines.append("| " + " | ".join([(m.label or m.name).replace("|", "\\|"), *cells]) + " |")
    lines.append("")
    for t in cfg.test_sets:
        if t.labels is False:
            lines.append(f"- {t.name}: no ground truth, no EPE to compare with")
            continue
        parts = [f"{key} vs EPE: Spearman {a['spearman']:.3f}, pairwise agreement {a['pairwise_agreement']:.3f} "
                 f"({a['n']} models)" for key, a in agreement.get(t.name, {}).items()]
        lines.append(f"- {t.name}: " + ("; ".join(parts) if parts else "fewer than two models with both numbers"))
    return "\n".join(lines) + "\n"


def markdown_ce(cfg, rows: list[dict]) -> str:
    """The CE table: one row per model, one column per test set (labelled or not), CE px (rank among the models
    of the column); the label-free number every test set has."""
    by = {(r["model"], r["test"]): r for r in rows}
    head = ["Model"] + [f"{t.name.replace('|', '/')} CE px (rank)" for t in cfg.test_sets]
    lines = ["## Consistency error per test set", "",
             f"Left-right consistency error (CE, px; image mean over the first {cfg.predict.max_pairs} pairs, whole "
             f"images; lower is better, rank among the models in parentheses): label-free, so measured on every "
             f"test set, with or without ground truth.", "",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * len(cfg.test_sets)]
    for m in cfg.models:
        cells = [_cell(by[(m.name, t.name)]["ce"], by[(m.name, t.name)]["ce_rank"], ".3f") for t in cfg.test_sets]
        lines.append("| " + " | ".join([(m.label or m.name).replace("|", "\\|"), *cells]) + " |")
    unlabelled = [t.name for t in cfg.test_sets if t.labels is False]
    if unlabelled:
        lines += ["", f"Without ground truth (CE only; their EPE / D1 cells above are —): {', '.join(unlabelled)}."]
    return "\n".join(lines) + "\n"
