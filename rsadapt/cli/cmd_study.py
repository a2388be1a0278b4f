"""``rsadapt study --config STUDY.json --out DIR``: train what is missing, evaluate all × all, write the tables."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("study", help="run a generalisation study: models x test sets -> tables and scatter plot")
    p.add_argument("--config", required=True, help="study JSON (models, test_sets, domains, eval, train_overrides)")
    p.add_argument("--out", required=True, help="output folder (runs/, evals/, study.md, study.csv, study_scatter.png)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..study import load_study, run_study

    cfg = load_study(args.config)
    summary = run_study(cfg, args.out, quiet=args.quiet)
    print((__import__("pathlib").Path(args.out) / "study.md").read_text(), end="")
    files = summary["files"]
    print(f"wrote {files['markdown']}, {files['csv']}" + (f", {files['scatter']}" if files["scatter"] else
                                                          " (no supervised/unsupervised pair: no scatter plot)"))
    return 0
