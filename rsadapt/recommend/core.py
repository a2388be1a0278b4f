"""``recommend_models`` (zoo models ranked by label-free scores on the target) and
``recommend_training_sets`` (candidate training sets ranked by domain distance to the target)."""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any, Sequence

from ..errors import RsadaptError
from .descriptors import DEFAULT_SEARCH_RANGE
from .profile import DEFAULT_MAX_PAIRS, GROUPS, domain_distance, profile_dataset
from .scores import SCORE_KEYS, combine, model_scores, target_pairs


@dataclass
class Recommendation:
    mode: str                 # "zoo" | "candidates"
    target: str
    rows: list[dict[str, Any]]  # ranked, best first; each has "rank" and "name"
    encoder: str | None
    settings: dict[str, Any] = field(default_factory=dict)
    target_profile: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "target": self.target, "encoder": self.encoder, "settings": self.settings,
                "ranking": self.rows, "target_profile": self.target_profile}


def _say(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"recommend: {msg}", file=sys.stderr, flush=True)


def _open_target(target):
    from ..api import load_dataset

    dataset = load_dataset(target, gt=False) if isinstance(target, str) else target
    spec = target if isinstance(target, str) else str(getattr(dataset, "spec", "target"))
    if len(dataset) == 0:
        raise RsadaptError(f"--target {spec}: the dataset holds no pair")
    return spec, dataset


def _rank(rows: list[dict], key: str) -> list[dict]:
    rows = sorted(rows, key=lambda r: (not math.isfinite(r.get(key, math.nan)), r.get(key, math.inf)))
    for i, r in enumerate(rows, 1):
        r["rank"] = i
    return rows


def recommend_training_sets(target, candidates: Sequence[str], *, max_pairs: int = DEFAULT_MAX_PAIRS,
                            encoder="auto", weights: dict[str, float] | None = None,
                            search_range=DEFAULT_SEARCH_RANGE, quiet: bool = True) -> Recommendation:
    """Candidate training sets (specs) ranked by their domain distance to ``target`` (closest first)."""
    from .encoder import FixedEncoder, build_encoder

    if not candidates:
        raise RsadaptError("recommend: no candidate training set given (--candidates SPEC ...)")
    if len(set(candidates)) != len(candidates):
        dup = next(c for c in candidates if list(candidates).count(c) > 1)
        raise RsadaptError(f"recommend: candidate {dup!r} given twice")
    for g, w in (weights or {}).items():
        if g not in GROUPS:
            raise RsadaptError(f"recommend: unknown distance group {g!r} (known: {', '.join(GROUPS)})")
        try:
            value = float(w)
        except (TypeError, ValueError):
            value = math.nan
        if isinstance(w, bool) or not math.isfinite(value) or value < 0:  # NaN would make every distance NaN
            raise RsadaptError(f"recommend: the weight of {g} must be a finite number ≥ 0, got {w!r}")
    if weights is not None and not any(weights.get(g, 1.0) > 0 for g in GROUPS):
        raise RsadaptError(f"recommend: the weights {weights} give every distance group weight 0")
    spec, dataset = _open_target(target)
    from ..api import load_dataset

    opened = [(c, load_dataset(c, gt=False)) for c in candidates]  # an unknown spec fails before any work
    enc = encoder if isinstance(encoder, FixedEncoder) or encoder is None else build_encoder(encoder)
    _say(f"profiling the target {spec} (encoder: {enc.name if enc else 'none'})", quiet)
    tprof = profile_dataset(dataset, spec=spec, max_pairs=max_pairs, encoder=enc, search_range=search_range)
    rows = []
    for c, ds in opened:
        _say(f"profiling candidate {c}", quiet)
        cprof = profile_dataset(ds, spec=c, max_pairs=max_pairs, encoder=enc, search_range=search_range)
        dist = domain_distance(tprof, cprof, weights)
        rows.append({"name": c, "distance": dist["total"], "groups": {g: dist[g] for g in GROUPS if g in dist},
                     "bands": cprof.bands, "bit_depth": cprof.bit_depth, "n_pairs": cprof.n_pairs})
    settings = {"max_pairs": max_pairs, "search_range": list(search_range), "weights": weights or {}}
    return Recommendation("candidates", spec, _rank(rows, "distance"), enc.name if enc else None, settings,
                          tprof.to_dict())


def _training_set(card) -> str:
    return card.training.data[0] if card.training.data else ""


def recommend_models(target, tags: Sequence[str] | None = None, *, max_pairs: int = DEFAULT_MAX_PAIRS,
                     crop: int | None = 512, encoder="auto", distance: bool = True,
                     search_range=DEFAULT_SEARCH_RANGE, quiet: bool = True) -> Recommendation:
    """Zoo models (all tags, or ``tags``) ranked by their combined label-free score on ``target``.

    With ``distance``, each row also gets the domain distance between the target and the training set its
    card names (when that spec can be opened here): the plot's x axis, not part of the ranking."""
    from .. import zoo
    from ..card import ModelCard
    from .encoder import build_encoder

    tags = list(tags) if tags else zoo.list_tags()
    if not tags:
        raise RsadaptError("recommend --zoo: the zoo holds no model (see `rsadapt zoo list`)")
    cards = {t: ModelCard.load(zoo.resolve(t) / "card.json") for t in tags}  # an unknown tag fails here
    spec, dataset = _open_target(target)
    enc = build_encoder(encoder) if distance else None  # a mistyped --encoder fails before any scoring
    pairs = target_pairs(dataset, max_pairs=max_pairs, crop=crop)  # read once, scored by every model
    rows, scores = [], {}
    for tag in tags:
        _say(f"scoring {tag} on {spec}", quiet)
        # the target's band count and bit depth: a 3-band 8-bit model serves 1-band 16-bit pairs through its
        # refitted input convs and a stretch to its bit depth (rsadapt.adapter.bitdepth)
        bands, bits = int(pairs[0][0].shape[0]), int(pairs[0][2])
        row = {"name": tag, "train_set": _training_set(cards[tag]), "manner": cards[tag].training.manner,
               "disp_range": list(cards[tag].disp_range)}
        if bands != cards[tag].in_chans:
            row["note"] = f"input convs refitted from {cards[tag].in_chans} to {bands} band(s)"
        try:
            model = zoo.load_model(tag, pretrained=True, in_chans=bands, bit_depth=bits).eval()
            s = model_scores(model, dataset, pairs=pairs)
        except RsadaptError as exc:  # e.g. a band count the architecture cannot take
            row["error"] = str(exc)
            s = {k: math.nan for k in SCORE_KEYS}
        row.update({k: s[k] for k in SCORE_KEYS})
        scores[tag] = {k: s[k] for k in SCORE_KEYS}
        rows.append(row)
    combined = combine({t: s for t, s in scores.items() if all(math.isfinite(v) for v in s.values())})
    for row in rows:
        row["combined"] = combined.get(row["name"], math.nan)
    enc_name = None
    if distance:
        enc_name = enc.name if enc else None
        _say(f"profiling the target {spec} (encoder: {enc_name or 'none'})", quiet)
        tprof = profile_dataset(dataset, spec=spec, max_pairs=max_pairs, encoder=enc, search_range=search_range)
        profiles: dict[str, Any] = {}
        for row in rows:
            train = row["train_set"]
            if not train:
                continue
            if train not in profiles:
                try:
                    _say(f"profiling the training set of {row['name']}: {train}", quiet)
                    profiles[train] = profile_dataset(train, max_pairs=max_pairs, encoder=enc,
                                                      search_range=search_range)
                except RsadaptError as exc:  # a card's spec may name data this machine does not have
                    profiles[train] = str(exc)
            prof = profiles[train]
            if isinstance(prof, str):
                row["distance_note"] = prof
            else:
                row["distance"] = domain_distance(tprof, prof)["total"]
    settings = {"max_pairs": max_pairs, "crop": crop, "search_range": list(search_range)}
    return Recommendation("zoo", spec, _rank(rows, "combined"), enc_name, settings)
