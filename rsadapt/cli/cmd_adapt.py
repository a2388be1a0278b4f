"""``rsadapt adapt --dataset SPEC [--model TAG] --out DIR``: label-free adaptation of a zoo model to the
user's own unlabelled pairs (pseudo height fields, real-texture warped pairs, consistency early stop)."""
from __future__ import annotations


def register(sub) -> None:
    from ..adaptation import AdaptPlan

    d = AdaptPlan()
    p = sub.add_parser("adapt", help="adapt a zoo model to your own unlabelled pairs (no ground truth read)",
                       description="Adapt a zoo model to unlabelled epipolar pairs: pseudo height fields from the "
                                   "model's left-right consistent prediction, training pairs warped from the "
                                   "target's own images, the left-right consistency (CE) of the real pairs as the "
                                   "early stop. Writes OUT/final (local-dir:OUT/final) and OUT/report.md.")
    p.add_argument("--dataset", required=True, metavar="SPEC", help="the target pairs (e.g. us3d:DIR, folder:DIR, "
                                                                     "list:FILE); ground truth, if any, is ignored")
    p.add_argument("--model", metavar="TAG", help="zoo model to start from (default: the best shipped one)")
    p.add_argument("--teacher", metavar="TAG",
                   help="zoo model whose left-right consistent predictions are the pseudo labels (default: the "
                        "student's own); its range must cover the student's; the adapted card records it and "
                        "carries its licence terms over")
    p.add_argument("--out", required=True, metavar="DIR", help="new output folder (or, with --resume, the folder "
                                                                "of an unfinished run)")
    p.add_argument("--resume", action="store_true",
                   help="continue the failed or killed run in --out (same --dataset, --model and settings): its "
                        "finished sources are reused, its training resumes from the last checkpoint")
    p.add_argument("--steps", type=int, default=d.max_steps, help=f"most training steps (default {d.max_steps})")
    p.add_argument("--eval-every", type=int, default=d.eval_every,
                   help=f"steps between CE evaluations (default {d.eval_every})")
    p.add_argument("--patience", type=int, default=d.patience,
                   help=f"evaluations without CE improvement before stopping (default {d.patience})")
    p.add_argument("--lr", type=float, default=d.lr, help=f"learning rate (default {d.lr:g})")
    p.add_argument("--max-pairs", type=int, default=d.max_pairs, help=f"pairs used (default {d.max_pairs})")
    p.add_argument("--crop", type=int, default=d.crop, help=f"training crop (default {d.crop})")
    p.add_argument("--real", type=float, default=d.real,
                   help=f"share of real re-aligned crops with pseudo labels (default {d.real:g})")
    p.add_argument("--val-crop", type=int, default=d.val_crop,
                   help=f"centre crop of the real pairs for the CE (default {d.val_crop})")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args) -> int:
    import math

    import torch

    from ..adaptation import AdaptPlan, run_adaptation
    from ..errors import RsadaptError

    for name in ("steps", "eval_every", "max_pairs", "crop", "val_crop"):
        if getattr(args, name) < 1:
            raise RsadaptError(f"adapt: --{name.replace('_', '-')} must be ≥ 1, got {getattr(args, name)}")
    if not (0 <= args.real <= 1):
        raise RsadaptError(f"adapt: --real must be in [0, 1], got {args.real}")
    if args.patience < 0:
        raise RsadaptError(f"adapt: --patience must be ≥ 0, got {args.patience}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise RsadaptError(f"adapt: --lr must be a positive number, got {args.lr}")
    if args.threads is not None:
        if args.threads < 1:
            raise RsadaptError(f"adapt: --threads must be ≥ 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    plan = AdaptPlan(max_steps=args.steps, eval_every=args.eval_every, patience=args.patience, lr=args.lr,
                     max_pairs=args.max_pairs, seed=args.seed, crop=args.crop, val_crop=args.val_crop,
                     real=args.real)
    final = run_adaptation(args.dataset, args.out, model_tag=args.model, plan=plan, quiet=args.quiet,
                           resume=args.resume, teacher=args.teacher)
    print(final)
    return 0
