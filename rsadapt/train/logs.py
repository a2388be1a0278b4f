"""Run logs: ``metrics.jsonl`` and ``metrics.csv`` (one row per evaluation) and ``curves.png``."""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from ..utils import atomic_write_text

CURVES = (("loss", "train loss"), ("val_loss", "validation loss"), ("ce", "consistency error (px)"),
          ("epe", "EPE (px)"), ("d1", "D1"))


def _json_value(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """Rewrite both tables from the whole history (a resumed run drops rows past its checkpoint)."""
    run_dir = Path(run_dir)
    lines = [json.dumps({k: _json_value(v) for k, v in row.items()}) for row in history]
    atomic_write_text(run_dir / "metrics.jsonl", "".join(line + "\n" for line in lines))
    columns: list[str] = []
    for row in history:
        columns.extend(k for k in row if k not in columns)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    atomic_write_text(run_dir / "metrics.csv", buf.getvalue())


def read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_curves(run_dir: Path, history: list[dict[str, Any]], *, best_step: int | None = None) -> Path | None:
    """The study's figure: each logged quantity against (fractional) epoch; the best evaluation marked."""
    present = [(k, label) for k, label in CURVES
               if any(isinstance(r.get(k), (int, float)) and math.isfinite(r[k]) for r in history)]
    if not present:
        return None
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(present), figsize=(3.6 * len(present), 3.0), squeeze=False)
    for ax, (key, label) in zip(axes[0], present):
        rows = [r for r in history if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
        ax.plot([r["epoch_float"] for r in rows], [r[key] for r in rows], marker="o", ms=3)
        best = [r for r in rows if r["step"] == best_step]
        if best:
            ax.axvline(best[0]["epoch_float"], color="tab:red", ls="--", lw=1, label="best")
            ax.legend(fontsize=7)
        ax.set_xlabel("epoch")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(run_dir) / "curves.png"
    tmp = path.with_name(".curves.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
