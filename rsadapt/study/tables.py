"""The study's tables and figure: rows model × train set × manner, an EPE | D1 column pair per test set.

Per column the best (lowest) value is **bold** and the second best <u>underlined</u>, ranked over the
cross-domain cells only; a cell whose train and test sets share a domain (same city and sensor) is
*italic* with a † and takes no rank — a model tested on its own domain says nothing about generalisation.
The EPE / D1 cells of a test set without ground truth are "—" (Markdown) / empty (CSV, marks ``unlabelled``),
unranked; its CE is in the study's CE table (:func:`rsadapt.study.predicted.markdown_ce`).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Collection

from ..losses import LABEL_FREE_MANNERS

METRICS = ("epe", "d1")


@dataclass
class Row:
    name: str
    arch: str
    train_set: str
    manner: str
    label: str = ""


@dataclass
class Cell:
    value: float
    in_domain: bool = False
    rank: int | None = None  # 1 best, 2 second best, None otherwise
    labelled: bool = True  # False: the test set has no ground truth (value nan, never ranked)


def rank_cells(table: dict[tuple[str, str, str], Cell]) -> None:
    """Set ``rank`` 1/2 per (test, metric) column among finite, cross-domain cells (ties share a rank)."""
    columns: dict[tuple[str, str], list[Cell]] = {}
    for (_, test, metric), cell in table.items():
        cell.rank = None
        if cell.labelled and not cell.in_domain and math.isfinite(cell.value):
            columns.setdefault((test, metric), []).append(cell)
    for cells in columns.values():
        values = sorted({c.value for c in cells})
        for c in cells:
            if c.value == values[0]:
                c.rank = 1
            elif len(values) > 1 and c.value == values[1]:
                c.rank = 2


def build_table(rows: list[Row], tests: list[str], results: dict[tuple[str, str], dict],
                in_domain: dict[tuple[str, str], bool], d1_key: str = "d1",
                unlabelled: Collection[str] = ()) -> dict[tuple[str, str, str], Cell]:
    """Cells keyed by (row name, test name, "epe" | "d1") from eval results keyed by (row name, test name);
    the cells of the ``unlabelled`` test sets are empty whatever the results say."""
    table = {}
    for row in rows:
        for test in tests:
            res = {} if test in unlabelled else results.get((row.name, test), {})
            for metric, key in (("epe", "epe"), ("d1", d1_key)):
                value = res.get(key)
                table[(row.name, test, metric)] = Cell(float("nan") if value is None else float(value),
                                                       bool(in_domain.get((row.name, test), False)),
                                                       labelled=test not in unlabelled)
    rank_cells(table)
    return table


def _text(metric: str, value: float) -> str:
    if not math.isfinite(value):
        return "—"
    return f"{100 * value:.2f}" if metric == "d1" else f"{value:.3f}"


def _md_cell(metric: str, cell: Cell) -> str:
    text = _text(metric, cell.value)
    if not cell.labelled:
        return text
    if cell.in_domain:
        return f"*{text}*†"
    if cell.rank == 1:
        return f"**{text}**"
    if cell.rank == 2:
        return f"<u>{text}</u>"
    return text


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_table(rows: list[Row], tests: list[str], table, *, title: str = "", d1_key: str = "d1") -> str:
    head = ["Model", "Train set", "Manner"] + [f"{_escape(t)} {m}" for t in tests for m in ("EPE (px)", "D1 (%)")]
    lines = [f"# {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * (2 * len(tests))]
    for row in rows:
        cells = [_md_cell(m, table[(row.name, t, m)]) for t in tests for m in METRICS]
        head_cells = [_escape(row.label or row.name), f"`{_escape(row.train_set)}`" if row.train_set else "", row.manner]
        lines.append("| " + " | ".join([*head_cells, *cells]) + " |")
    lines += ["", f"**Bold**: best, <u>underlined</u>: second best per column, over cross-domain cells. "
              f"*Italic*†: train and test share a domain (same city and sensor), left out of the ranking. "
              f"D1 = `{d1_key}` of rsadapt.metrics."]
    unlabelled = [t for t in tests if rows and not table[(rows[0].name, t, "epe")].labelled]
    if unlabelled:
        lines[-1] += f" —: no ground truth ({', '.join(_escape(t) for t in unlabelled)}), not evaluated."
    return "\n".join(lines) + "\n"


def csv_table(rows: list[Row], tests: list[str], table) -> str:
    """The same layout as numbers (D1 as a fraction) plus a marks column per test set."""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["model", "train_set", "manner"] + [f"{t} {m}" for t in tests for m in ("EPE", "D1", "marks")])
    for row in rows:
        values = []
        for t in tests:
            marks = []
            for m in METRICS:
                cell = table[(row.name, t, m)]
                values.append("" if not math.isfinite(cell.value) else repr(cell.value))
                if cell.rank:
                    marks.append(f"{m}:{'best' if cell.rank == 1 else 'second'}")
            if not table[(row.name, t, "epe")].labelled:
                marks = ["unlabelled"]
            elif table[(row.name, t, "epe")].in_domain:
                marks = ["in-domain"]
            values.append(";".join(marks))
        writer.writerow([row.name, row.train_set, row.manner, *values])
    return buf.getvalue()


def scatter_points(rows: list[Row], tests: list[str], table) -> list[dict]:
    """(supervised EPE, unsupervised EPE) of every arch × train set × test set that has both manners."""
    by_key: dict[tuple[str, str], dict[str, Row]] = {}
    for row in rows:
        group = "unsupervised" if row.manner in LABEL_FREE_MANNERS else row.manner
        by_key.setdefault((row.arch, row.train_set), {})[group] = row
    points = []
    for (arch, train_set), manners in by_key.items():
        if "supervised" not in manners or "unsupervised" not in manners:
            continue
        for t in tests:
            sup = table[(manners["supervised"].name, t, "epe")]
            uns = table[(manners["unsupervised"].name, t, "epe")]
            if sup.labelled and uns.labelled and math.isfinite(sup.value) and math.isfinite(uns.value):
                points.append({"arch": arch, "train_set": train_set, "test": t, "supervised": sup.value,
                               "unsupervised": uns.value, "in_domain": sup.in_domain or uns.in_domain})
    return points


def scatter_plot(points: list[dict], path: Path, *, title: str = "") -> Path | None:
    """Supervised (x) vs unsupervised (y) EPE; both axes inverted (better is up-right), diagonal drawn,
    in-domain points highlighted. Above the diagonal the unsupervised model generalises better."""
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 5.0), dpi=120)
    xs = [p["supervised"] for p in points]
    ys = [p["unsupervised"] for p in points]
    lo, hi = min(xs + ys), max(xs + ys)
    pad = 0.05 * (hi - lo or 1.0)
    lo, hi = lo - pad, hi + pad
    ax.plot([lo, hi], [lo, hi], color="0.5", lw=1, ls="--", label="equal EPE")
    cross = [p for p in points if not p["in_domain"]]
    inside = [p for p in points if p["in_domain"]]
    if cross:
        ax.scatter([p["supervised"] for p in cross], [p["unsupervised"] for p in cross], c="tab:blue", s=36,
                   label="cross-domain")
    if inside:
        ax.scatter([p["supervised"] for p in inside], [p["unsupervised"] for p in inside], c="tab:red", marker="*",
                   s=110, edgecolors="k", linewidths=0.5, label="in-domain")
    for p in points:
        ax.annotate(f"{p['arch']}→{p['test']}", (p["supervised"], p["unsupervised"]), fontsize=6,
                    xytext=(3, 3), textcoords="offset points")
    ax.set_xlim(hi, lo)  # inverted: lower EPE to the right / top
    ax.set_ylim(hi, lo)
    ax.set_xlabel("supervised EPE (px)")
    ax.set_ylabel("unsupervised EPE (px)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
