"""The ledger of a ``predict`` run in ``--out-dir``: what is done (with the checksums of its outputs) and
what failed, so that a rerun after a kill or a failed rank redoes only the rest.

``DIR/ledger/rank-<r>.jsonl``: one JSON line per finished item, appended and fsync'ed by the rank that did
it (one file per rank: appends of several machines to one file on a network file system can interleave).
A rerun reads every file, whatever the number of processes it runs with. An item is a scene (``--batch``)
or a band of tile rows of one scene (``--left/--right`` over several processes), plus the ``merge`` of a
scene's bands. An item counts as done when its latest entry says ``done``, was made with the same
settings (``config``: model weights, tiling, outputs) and each output still has the checksum recorded.
"""
from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Iterable

from ..utils import OutputError, ensure_folder, os_reason, sha256_file

LEDGER_DIR = "ledger"


def config_key(model, **settings: Any) -> str:
    """A short hash of everything that changes the outputs: the model's weights, range and normalisation,
    and the tiling / output settings."""
    import torch

    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        t = tensor.detach().cpu().contiguous()
        h.update(str(t.dtype).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    disp_range = getattr(model, "disp_range", None)
    normalizer = getattr(getattr(model, "normalizer", None), "mode", None)
    h.update(json.dumps({"disp_range": list(disp_range) if disp_range is not None else None,
                         "normalization": normalizer, **settings}, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


class Ledger:
    """Read and append the ledger of one output folder (see the module docstring)."""

    def __init__(self, folder, rank: int = 0) -> None:
        self.folder = Path(folder) / LEDGER_DIR
        self.rank = rank

    @property
    def path(self) -> Path:
        return self.folder / f"rank-{self.rank}.jsonl"

    def entries(self) -> list[dict[str, Any]]:
        """Every entry of every rank's file, oldest first; a torn last line (a kill mid-write) is skipped."""
        rows = []
        if not self.folder.is_dir():
            return rows
        for path in sorted(self.folder.glob("rank-*.jsonl")):
            try:
                lines = path.read_text().splitlines()
            except OSError:
                continue
            for line in lines:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(row, dict) and "item" in row:
                    rows.append(row)
        rows.sort(key=lambda r: float(r.get("time", 0.0)))
        return rows

    def latest(self) -> dict[str, dict[str, Any]]:
        """The latest entry of each item."""
        out: dict[str, dict[str, Any]] = {}
        for row in self.entries():
            out[row["item"]] = row
        return out

    def append(self, row: dict[str, Any]) -> dict[str, Any]:
        row = {"time": time.time(), "rank": self.rank, "host": socket.gethostname(), "peak_rss_mb": _peak_rss_mb(),
               **row}
        line = json.dumps(row, sort_keys=True) + "\n"
        try:
            ensure_folder(self.folder, "ledger folder")
            with open(self.path, "a+b") as fh:
                if fh.tell() > 0:  # a torn last line (a kill mid-write) must not swallow this entry
                    fh.seek(-1, os.SEEK_END)
                    if fh.read(1) != b"\n":
                        line = "\n" + line
                fh.write(line.encode("utf-8"))
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise OutputError(f"cannot append to the ledger {self.path}: {os_reason(exc)}") from None
        return row


class LedgerTail:
    """The entries appended to every rank's file since the last :meth:`read` (complete lines only; a
    line still being written waits for the next read): a progress poll costs what was appended, not
    the whole ledger."""

    def __init__(self, ledger: Ledger) -> None:
        self.folder = ledger.folder
        self.offsets: dict[Path, int] = {}

    def read(self) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        if not self.folder.is_dir():
            return rows
        for path in sorted(self.folder.glob("rank-*.jsonl")):
            start = self.offsets.get(path, 0)
            try:
                with open(path, "rb") as fh:
                    fh.seek(start)
                    data = fh.read()
            except OSError:
                continue
            end = data.rfind(b"\n")
            if end < 0:
                continue
            self.offsets[path] = start + end + 1
            for line in data[:end].splitlines():
                try:
                    row = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    continue
                if isinstance(row, dict) and "item" in row:
                    rows.append(row)
        rows.sort(key=lambda r: float(r.get("time", 0.0)))
        return rows


def _peak_rss_mb() -> float | None:
    """This process's peak resident memory so far (MB), where the platform tells it."""
    try:
        import resource
    except ImportError:  # Windows
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (2 ** 20 if sys.platform == "darwin" else 1024), 1)


def checksums(paths: Iterable[Path]) -> dict[str, str]:
    """``{file name: sha256}`` of outputs (names relative to the output folder's files)."""
    return {str(p): sha256_file(p) for p in paths}


def still_done(row: dict[str, Any] | None, config: str) -> bool:
    """True when ``row`` records a success with ``config`` whose outputs all still have their checksums."""
    if not row or row.get("status") != "done" or row.get("config") != config:
        return False
    for path, digest in (row.get("outputs") or {}).items():
        p = Path(path)
        if not p.is_file() or sha256_file(p) != digest:
            return False
    return True
