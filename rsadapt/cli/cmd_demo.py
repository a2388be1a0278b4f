"""``rsadapt demo``: evaluate a zoo model on a new synthetic domain, adapt it unsupervised with the
consistency early stop, evaluate again, write DIR/report.md."""
from __future__ import annotations


def register(sub) -> None:
    from ..demo import DEFAULT_MODEL

    p = sub.add_parser("demo", help="the main job: unsupervised adaptation of a zoo model to a new synthetic domain")
    p.add_argument("--out", default="demo-out", help="output folder (default: demo-out)")
    p.add_argument("--quick", action="store_true", help="smaller domain and fewer steps (under a minute)")
    p.add_argument("--model", default=None, help=f"zoo tag or local model dir (default: {DEFAULT_MODEL})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars or step lines")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..demo import DEFAULT_MODEL, run_demo

    run_demo(args.out, quick=args.quick, model=args.model or DEFAULT_MODEL, seed=args.seed, quiet=args.quiet)
    return 0
