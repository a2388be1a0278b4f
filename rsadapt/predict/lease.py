"""Output folders shared by predictions running at the same time.

A prediction keeps hidden temp files beside its outputs while it runs (the accumulators
``.rsadapt-<view>-*.f32``, the half-written ``.<name>.*.tmp`` TIFFs); a run into ``--out-dir`` first
removes such files left by a killed run. Two runs into one folder must not take each other's live temp
files for a killed run's: every process with temp files in a folder holds a *shared* ``flock`` on the
folder itself (no lock file is created), and the clean-up runs only for a process that gets the
*exclusive* lock at once, i.e. when no other prediction works in the folder. The locks go with the
process, so a killed run leaves nothing that blocks the next one.

Where ``flock`` is missing (Windows) the clean-up runs as before (an open file cannot be removed there);
where the folder cannot be locked (some network file systems) it is skipped: a stale hidden file is
better than a live one removed.
"""
from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Callable, Iterable

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None


class FolderLease:
    """Shared locks on output folders for as long as this object is open (``with`` or :meth:`close`)."""

    def __init__(self, folders: Iterable = ()) -> None:
        self._fds: dict[str, int] = {}
        for folder in folders:
            self.add(folder)

    def _open(self, folder) -> tuple[str, int | None]:
        key = os.path.realpath(folder)
        if fcntl is None or key in self._fds or not os.path.isdir(key):
            return key, None
        try:
            return key, os.open(key, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        except OSError:
            return key, None

    def add(self, folder) -> None:
        """Hold a shared lock on ``folder`` (when it exists and can be locked; waits while a clean-up runs)."""
        key, fd = self._open(folder)
        if fd is None:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
        except OSError:
            os.close(fd)
            return
        self._fds[key] = fd

    def add_cleaning(self, folder, cleanup: Callable[[], None]) -> bool:
        """Run ``cleanup`` (removing a killed run's temp files) only when no other process holds ``folder``,
        then hold a shared lock on it like :meth:`add`. Returns whether the clean-up ran."""
        if fcntl is None:  # no advisory locks: clean as before
            cleanup()
            return True
        key, fd = self._open(folder)
        if fd is None:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            cleaned = False
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):  # cannot lock here: no clean-up
                os.close(fd)
                return False
        else:
            cleaned = True
            try:
                cleanup()
            except BaseException:
                os.close(fd)
                raise
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
        except OSError:
            os.close(fd)
            return cleaned
        self._fds[key] = fd
        return cleaned

    def close(self) -> None:
        for fd in self._fds.values():
            try:
                os.close(fd)  # releases the lock
            except OSError:
                pass
        self._fds = {}

    def __enter__(self) -> "FolderLease":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def output_folders(paths: Iterable) -> list[Path]:
    """The distinct folders of some output paths (None skipped), in order."""
    seen: dict[str, Path] = {}
    for p in paths:
        if p is None:
            continue
        parent = Path(os.path.abspath(p)).parent
        seen.setdefault(str(parent), parent)
    return list(seen.values())
