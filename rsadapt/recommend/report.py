"""A recommendation as a ranked text table, a JSON file and a plot (domain distance vs score)."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

from ..errors import RsadaptError
from .profile import GROUPS


def _f(value, fmt: str) -> str:
    return format(value, fmt) if isinstance(value, (int, float)) and math.isfinite(value) else "—"


def table(rec) -> str:
    if rec.mode == "zoo":
        head = f"{'rank':>4}  {'model':<24} {'CE px':>7} {'census':>7} {'bounds %':>8} {'combined':>8} {'train-set dist':>14}"
        lines = [head]
        for r in rec.rows:
            lines.append(f"{r['rank']:>4}  {r['name']:<24} {_f(r['ce'], '.3f'):>7} {_f(r['census'], '.4f'):>7} "
                         f"{_f(100 * r['bounds'] if math.isfinite(r['bounds']) else math.nan, '.2f'):>8} "
                         f"{_f(r['combined'], '.3f'):>8} {_f(r.get('distance', math.nan), '.3f'):>14}")
            if r.get("error"):
                lines.append(f"      ! {r['error']}")
            elif r.get("note"):
                lines.append(f"      · {r['note']}")
        lines.append("lower is better everywhere; combined: CE relative to these models, raised where the census "
                     "residual or the share at the range bounds flags a failure CE cannot see (0 = most "
                     "consistent, no flag); train-set dist: domain distance of the card's training set")
    else:
        groups = [g for g in GROUPS if any(g in r["groups"] for r in rec.rows)]
        width = max([9] + [len(r["name"]) for r in rec.rows])
        lines = [f"{'rank':>4}  {'candidate':<{width}} {'distance':>8} " + " ".join(f"{g[:10]:>10}" for g in groups)]
        for r in rec.rows:
            lines.append(f"{r['rank']:>4}  {r['name']:<{width}} {_f(r['distance'], '.3f'):>8} "
                         + " ".join(f"{_f(r['groups'].get(g, math.nan), '.3f'):>10}" for g in groups))
        lines.append("distance: mean over the groups of the standardised difference of descriptor means "
                     "(0 = indistinguishable from the target); closest first")
    return "\n".join(lines)


def _atomic_write(path: Path, write) -> None:
    """Write through a temporary file renamed into place: a failure (read-only folder, full disk) leaves an
    existing file intact, no temporary file, and is one :class:`~rsadapt.utils.OutputError` naming ``path``."""
    from ..utils import output_error

    path = Path(path)
    if not path.parent.exists():
        raise RsadaptError(f"cannot write {path}: folder {path.parent} does not exist")
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        if isinstance(exc, RsadaptError):
            raise
        raise output_error(path, exc) from None
    finally:
        if tmp.exists():
            try:
                tmp.unlink()
            except OSError:
                pass


def json_text(rec) -> str:
    from ..evaluate import json_ready

    return json.dumps(json_ready(rec.to_dict()), indent=1) + "\n"


def write_json(rec, path) -> Path:
    text = json_text(rec)
    _atomic_write(Path(path), lambda p: p.write_text(text))
    return Path(path)


def write_plot(rec, path) -> Path | None:
    """Zoo: training-set distance (x; CE when no distance is known) against the combined score (y).
    Candidates: each candidate's distance split into its groups' shares. None when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    if rec.mode == "zoo":
        rows = [r for r in rec.rows if math.isfinite(r.get("combined", math.nan))]
        use_dist = any(math.isfinite(r.get("distance", math.nan)) for r in rows)
        xs = [r.get("distance", math.nan) if use_dist else r["ce"] for r in rows]
        ys = [r["combined"] for r in rows]
        ax.scatter(xs, ys, c="tab:blue", s=40)
        for r, x, y in zip(rows, xs, ys):
            ax.annotate(f"{r['rank']}. {r['name']}", (x, y), fontsize=7, xytext=(4, 3), textcoords="offset points")
        ax.set_xlabel("domain distance of the training set to the target" if use_dist else "CE (px)")
        ax.set_ylabel("combined label-free score (lower is better)")
    else:
        groups = [g for g in GROUPS if any(g in r["groups"] for r in rec.rows)]
        names = [r["name"] for r in rec.rows][::-1]
        left = [0.0] * len(names)
        weights = {g: float(rec.settings.get("weights", {}).get(g, 1.0)) for g in groups}
        norm = sum(weights.values()) or 1.0
        for g in groups:
            # the total is the weighted mean of the groups: each bar segment is one group's share of it
            part = [weights[g] * r["groups"].get(g, 0.0) / norm for r in rec.rows][::-1]
            ax.barh(range(len(names)), part, left=left, label=g)
            left = [a + b for a, b in zip(left, part)]
        ax.set_yticks(range(len(names)))
        ax.set_yticklabels([n if len(n) <= 48 else n[:45] + "…" for n in names], fontsize=6)
        ax.set_xlabel("domain distance to the target (closest at the top)")
        ax.legend(fontsize=6, loc="upper right")
    ax.set_title(f"rsadapt recommend: {rec.target}"[:90], fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _atomic_write(Path(path), lambda p: fig.savefig(p, format=Path(path).suffix.lstrip(".") or "png"))
    plt.close(fig)
    return Path(path)
