"""Small shared helpers: atomic writes, output checks, hashing."""
from __future__ import annotations

import errno
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Iterable

from .errors import RsadaptError


class OutputError(RsadaptError, OSError):
    """An output cannot be written (read-only folder, disk full, not a file...). Also an ``OSError`` so
    callers that handle I/O failures keep doing so."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def os_reason(exc: OSError) -> str:
    """Why an OSError happened, in a few words."""
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "folder is not writable" if exc.errno != errno.EROFS else "read-only file system"
    return exc.strerror or type(exc).__name__


def output_error(path, exc: OSError, what: str = "output") -> OutputError:
    """An :class:`OutputError` naming ``path`` and why ``exc`` happened (one line)."""
    return OutputError(f"cannot write {what} {path}: {os_reason(exc)}")


def ensure_folder(folder: Path, what: str = "output") -> Path:
    """Create ``folder`` (and parents); a clean error naming it when that is impossible."""
    folder = Path(folder)
    if folder.is_dir():
        return folder
    if folder.exists():
        raise OutputError(f"cannot write {what} into {folder}: it is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {what} folder {folder}: {os_reason(exc)}") from None
    return folder


def check_output(path, *, inputs: Iterable = (), what: str = "output") -> Path:
    """Refuse an output path before any work: a folder, one of ``inputs``, or in a folder where no file
    can be created (probed with a temp file that is removed at once)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {what} {path}: it is a folder")
    for item in inputs:
        if item is None:
            continue
        try:
            same = Path(item).exists() and path.exists() and os.path.samefile(item, path)
        except OSError:
            same = False
        if same or Path(os.path.abspath(item)) == Path(os.path.abspath(path)):
            raise OutputError(f"{what} {path} is also an input; refusing to overwrite an input")
    ensure_folder(path.parent, what)
    try:
        fd, tmp = make_temp_beside(path)
    except OSError as exc:
        raise output_error(path, exc, what) from None
    os.close(fd)
    os.unlink(tmp)
    return path


def make_temp_beside(path: Path) -> tuple[int, str]:
    """A temp file next to ``path`` with ordinary permissions (mkstemp's are 0600)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, 0o666 & ~_umask())
    return fd, tmp


def _unlink_quietly(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def write_temp_beside(path: Path, data: bytes, what: str = "output") -> str:
    """``data`` fsynced into a new temp file next to ``path``; returns its name (the caller renames it)."""
    path = Path(path)
    ensure_folder(path.parent, what)
    try:
        fd, tmp = make_temp_beside(path)
    except OSError as exc:
        raise output_error(path, exc, what) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException as exc:
        _unlink_quietly(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, RsadaptError):
            raise output_error(path, exc, what) from None
        raise
    return tmp


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, then rename: a crash never leaves half a file, and a
    failure (read-only folder, disk full) leaves the old file as it was and raises :class:`OutputError`."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write output {path}: it is a folder")
    tmp = write_temp_beside(path, data)
    try:
        os.replace(tmp, path)
    except OSError as exc:
        _unlink_quietly(tmp)
        raise output_error(path, exc) from None


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


class OutputSet:
    """Several outputs that appear together or not at all: each is staged in a temp file beside its
    destination; :meth:`commit` renames them all into place, and leaving the ``with`` block without a
    commit (any failure) removes every temp file and leaves the old outputs untouched."""

    def __init__(self) -> None:
        self._staged: list[tuple[str, Path]] = []

    def __enter__(self) -> "OutputSet":
        return self

    def stage_bytes(self, path, data: bytes, what: str = "output") -> None:
        path = Path(path)
        if path.is_dir():
            raise OutputError(f"cannot write {what} {path}: it is a folder")
        self._staged.append((write_temp_beside(path, data, what), path))

    def stage_temp(self, tmp: str, path) -> None:
        """Adopt an already written temp file (it must lie in the destination's folder)."""
        self._staged.append((tmp, Path(path)))

    def commit(self) -> None:
        try:
            for tmp, path in self._staged:
                os.replace(tmp, path)
        except OSError as exc:
            raise output_error(path, exc) from None
        finally:
            self.discard()

    def discard(self) -> None:
        for tmp, _ in self._staged:
            if os.path.exists(tmp):
                _unlink_quietly(tmp)
        self._staged = []

    def __exit__(self, *exc) -> None:
        self.discard()


MEMORY_LIMIT_ENV = "RSADAPT_MEMORY_LIMIT"


def _parse_size(text: str) -> int:
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    scale = {"K": 2 ** 10, "M": 2 ** 20, "G": 2 ** 30, "T": 2 ** 40}.get(t[-1:], 1)
    try:
        return int(float(t[:-1] if scale > 1 else t) * scale)
    except ValueError:
        raise RsadaptError(f"{MEMORY_LIMIT_ENV}={text!r} is not a size (e.g. 8G, 512M)") from None


def memory_limit(device=None) -> tuple[int, str]:
    """``(bytes, where it comes from)``: $RSADAPT_MEMORY_LIMIT, else the GPU's memory, else the host's
    available memory (Linux /proc/meminfo; 16 GiB when unknown)."""
    env = os.environ.get(MEMORY_LIMIT_ENV, "").strip()
    if env:
        return _parse_size(env), f"${MEMORY_LIMIT_ENV}"
    if device is not None and str(device).startswith("cuda"):
        import torch

        dev = torch.device(device)
        if torch.cuda.is_available():
            return int(torch.cuda.get_device_properties(dev).total_memory), f"memory of {dev}"
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "available memory"
    except OSError:
        pass
    return 16 * 2 ** 30, "assumed memory"


def check_whole_read(path, shape, itemsize: int, what: str = "") -> None:
    """Refuse to read a ``shape`` raster of ``itemsize``-byte samples whole when it exceeds
    :func:`memory_limit`, with one line naming the file, both sizes and where the limit comes from."""
    declared = 1
    for n in shape:
        declared *= int(n)
    declared *= int(itemsize)
    limit, source = memory_limit()
    if declared > limit:
        raise RsadaptError(f"cannot read {what}{path}: it declares a {'x'.join(str(int(n)) for n in shape)} image of "
                           f"{declared / 2 ** 30:.1f} GiB, more than the {limit / 2 ** 30:.1f} GiB limit ({source}) "
                           f"for reading it whole (use rsadapt.io.open_raster for windows)")


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            block = fh.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


KEEP_MEMORY_ENV = "RSADAPT_KEEP_MEMORY"
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # glibc's mallopt parameters (malloc.h)


def keep_memory_requested() -> bool:
    """Whether ``$RSADAPT_KEEP_MEMORY`` asks for :func:`keep_freed_memory` (1/0, true/false, yes/no)."""
    text = os.environ.get(KEEP_MEMORY_ENV, "").strip().lower()
    if text in ("", "0", "false", "no", "off"):
        return False
    if text in ("1", "true", "yes", "on"):
        return True
    raise RsadaptError(f"{KEEP_MEMORY_ENV}={text!r} must be 1/0, true/false, yes/no")


def keep_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse: no ``mmap`` for large blocks, no trimming, one arena.

    By default glibc serves a block above 32 MB with a fresh ``mmap`` and unmaps it on free, so each
    large feature map of a CPU forward costs page faults and the kernel's clearing of its pages: 20-50 %
    of a 1024² forward on a 2-core CPU (``benchmarks/bench_alloc.py``). With this, freed blocks are
    reused, at the price of the process keeping its peak resident (and some fragmentation: 10-60 % more
    resident memory, measured). Process-wide and not undone; call it before the work.
    Returns False (and changes nothing) where the C library is not glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 - glibc only
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_MAX, 0) and mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) and mallopt(_M_ARENA_MAX, 1))
