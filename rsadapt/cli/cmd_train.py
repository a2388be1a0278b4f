"""``rsadapt train --config CONFIG.json --out RUN_DIR [--set key=value ...] [--resume] [--quiet]``.

Under ``torchrun --nproc_per_node=N -m rsadapt train ...`` the run is data-parallel (gloo on CPU,
nccl on GPU); only rank 0 writes and prints.
"""
from __future__ import annotations

import json
import os


def register(sub) -> None:
    p = sub.add_parser("train", help="train or fine-tune a model (supervised / unsupervised, consistency early stop)",
                       description="Train per a JSON config; the resolved config, checkpoints, metrics.jsonl/csv, "
                                   "curves.png, best.safetensors and the zoo-ready final/ go to RUN_DIR.",
                       epilog="Data-parallel on several processes (gloo on CPU, nccl on GPU; only rank 0 writes "
                              "and prints): torchrun --nproc_per_node=N -m rsadapt train --config CONFIG.json "
                              "--out RUN_DIR. The config's batch size is the global one, split over the processes (it must "
                              "be a multiple of N); BatchNorm statistics stay per process.")
    p.add_argument("--config", metavar="CONFIG.json", help="training config (optional with --resume: "
                                                            "RUN_DIR/config.json is used)")
    p.add_argument("--out", metavar="RUN_DIR", help="run directory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, value parsed as JSON (e.g. --set optim.lr=1e-4)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR from its last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bars or evaluation lines")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--help-config", action="store_true", help="list every config key with its default and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import RsadaptError
    from ..train.config import describe, load_config_file, resolve_config

    if args.help_config:
        for key, types, default, doc in describe():
            print(f"{key:<28} {types:<12} {json.dumps(default):<14} {doc}")
        return 0
    if args.config:
        source = args.config
    elif args.resume and args.out and os.path.exists(os.path.join(args.out, "config.json")):
        source = os.path.join(args.out, "config.json")
    else:
        raise RsadaptError("train: --config CONFIG.json is required (or --resume with an existing --out RUN_DIR)")
    user = load_config_file(source)
    try:
        resolved = resolve_config(user, args.overrides)
    except RsadaptError as exc:
        if args.config:
            raise
        raise RsadaptError(f"{source}: {exc}") from None  # the run's saved config: name the file
    if args.print_config:
        print(json.dumps(resolved, indent=2))
        return 0
    if not args.out:
        raise RsadaptError("train: --out RUN_DIR is required")
    check_run_dir(args.out)
    from ..train import run_training

    result = run_training(resolved, args.out, resume=args.resume, quiet=args.quiet)
    if int(os.environ.get("RANK", "0") or 0) == 0 and not args.quiet:
        print(result.final_dir)
    return 0


def check_run_dir(out) -> None:
    """Refuse, before any data or model is built, a run directory that cannot be written: a file, under a
    file, or in a folder where no file can be created (probed with a temp file, removed at once; nothing
    is created on the way)."""
    import tempfile
    from pathlib import Path

    from ..utils import OutputError, os_reason

    path = Path(out)
    if path.exists() and not path.is_dir():
        raise OutputError(f"train --out {out}: it is a file, not a run directory")
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"train --out {out}: {probe} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".rsadapt-probe-", suffix=".tmp", dir=probe)
    except OSError as exc:
        where = "" if probe == path else f" ({probe})"
        raise OutputError(f"cannot write train --out {out}{where}: {os_reason(exc)}") from None
    os.close(fd)
    os.unlink(tmp)
