"""What several verbs share: the arguments that name a model and run it (``--model``, ``--disp-range``,
``--normalization``, ``--in-chans``, ``--device``; read by :mod:`rsadapt.resolver`), one meaning of
``--quiet`` and one way to announce a deprecated flag."""
from __future__ import annotations

import sys


def show_progress(quiet: bool) -> bool:
    """Progress bars go to stderr, shown when it is a terminal, never with ``--quiet``."""
    return not quiet and bool(getattr(sys.stderr, "isatty", lambda: False)())


def deprecated_alias(used: str, instead: str) -> None:
    print(f"rsadapt: warning: `{used}` is deprecated; use {instead}", file=sys.stderr)


def add_model_arguments(p) -> None:
    """``--model`` and what a bare architecture name needs (eval, predict)."""
    p.add_argument("--model", required=True, help="zoo tag, local-dir:DIR, DIR, or an architecture name "
                   "(untrained; needs --disp-range and --normalization)")
    p.add_argument("--disp-range", nargs=2, type=int, metavar=("DMIN", "DMAX"), help="range of a bare architecture")
    p.add_argument("--normalization", choices=("image", "none"), help="normalisation of a bare architecture")
    p.add_argument("--in-chans", type=int, help="bands of a bare architecture (default: the data's)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (default: cpu)")
