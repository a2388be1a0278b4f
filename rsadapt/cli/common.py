"""What several verbs share: one meaning of ``--quiet`` and one way to announce a deprecated flag."""
from __future__ import annotations

import sys


def show_progress(quiet: bool) -> bool:
    """Progress bars go to stderr, shown when it is a terminal, never with ``--quiet``."""
    return not quiet and bool(getattr(sys.stderr, "isatty", lambda: False)())


def deprecated_alias(used: str, instead: str) -> None:
    print(f"rsadapt: warning: `{used}` is deprecated; use {instead}", file=sys.stderr)
