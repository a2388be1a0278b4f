"""The ``rsadapt`` console script. User errors print one line and exit 2; ``--debug`` shows tracebacks."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .. import __version__
from ..errors import RsadaptError

# Verb modules, in the order `rsadapt --help` lists them. Each defines
# ``register(subparsers)`` adding its parser with ``set_defaults(func=run)``; ``run(args) -> int``.
VERB_MODULES = [
    "demo", "plugins", "models", "datasets", "inspect", "synth", "metrics", "stats", "convert",
    "train", "adapt", "eval", "predict", "export", "study", "recommend", "zoo",
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's own convention too)
        self.exit(2, f"rsadapt: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rsadapt", description="Satellite stereo matching: adapt networks, train, evaluate, predict.")
    parser.add_argument("--version", action="version", version=f"rsadapt {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--keep-memory", action="store_true",
                        help="let the C allocator keep freed memory for reuse (glibc): CPU forwards of large "
                             "tiles run 1.2-2x faster, the process keeps its peak memory (also "
                             "$RSADAPT_KEEP_MEMORY=1)")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    for verb in VERB_MODULES:  # every listed verb is built in: one that fails to import is a bug, not a skip
        importlib.import_module(f"rsadapt.cli.cmd_{verb}").register(sub)
    return parser


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Library warnings (torch UserWarnings, plugin failures...) as one ``rsadapt: warning:`` line."""
    text = _one_line(message)
    if not text.startswith("rsadapt: "):
        text = f"rsadapt: warning: {text}"
    print(text, file=sys.stderr if file is None else file)


class _WarningLines(logging.Handler):
    """Library log records (tifffile's) as ``rsadapt: warning:`` lines."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)

    def emit(self, record) -> None:
        try:
            print(f"rsadapt: warning: {record.name}: {_one_line(record.getMessage())}", file=sys.stderr)
        except Exception:  # noqa: BLE001 - a log line must never break a command
            pass


def _route_library_warnings() -> None:
    import warnings

    warnings.showwarning = _show_warning
    for name in ("tifffile",):
        logger = logging.getLogger(name)
        if not any(isinstance(h, _WarningLines) for h in logger.handlers):
            logger.addHandler(_WarningLines())
        logger.propagate = False


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if not debug:
        _route_library_warnings()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        from ..utils import keep_freed_memory, keep_memory_requested

        if (args.keep_memory or keep_memory_requested()) and not keep_freed_memory():
            print("rsadapt: warning: --keep-memory: the C library is not glibc; the allocator is unchanged",
                  file=sys.stderr)
        return int(args.func(args) or 0)
    except RsadaptError as exc:
        if debug:
            raise
        print(f"rsadapt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rsadapt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `rsadapt ... | head`: the reader went away, nothing is wrong
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def run() -> None:
    sys.exit(main())


if __name__ == "__main__":
    run()
