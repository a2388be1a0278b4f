"""``predict`` over several processes and machines (torchrun), resumable, with a ledger in ``--out-dir``:
what its two ways of sharing the work have in common.

Launched as ``torchrun --nproc_per_node N [--nnodes ...] -m rsadapt predict ... --out-dir DIR``, the ranks
set up the process group of :mod:`rsadapt.parallel` (gloo on CPU, nccl on GPUs, one GPU per local rank).
Without torchrun the same code runs as one process.

- ``--batch`` (:mod:`rsadapt.predict.dealing`): rank 0 deals the scenes not done yet out to the ranks,
  each predicts its scenes with :func:`rsadapt.predict.scene.predict_scene`;
- one scene (``--left/--right``, :mod:`rsadapt.predict.bands`): the scene's rows are cut into bands of
  tile rows shared by the ranks, and rank 0 merges them into outputs bit-identical to one process's.

Ranks talk once (rank 0 broadcasts the plan); afterwards they only append to the ledger, which rank 0
polls for its progress lines and the end of the run (:class:`Progress`). A scene that fails is one
``failed`` line in the ledger (and one ``rsadapt: error:`` line) and does not stop the others; a rerun
redoes it.
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import RsadaptError
from .ledger import Ledger, LedgerTail

POLL_SECONDS = 0.5


@dataclass
class RunSettings:
    """How every scene of the run is predicted (the same on every rank)."""

    tile: int
    overlap: int
    ramp: str = "linear"
    nodata: float | None = None
    lr_threshold: float = 1.0
    device: Any = None
    progress: bool = True  # rank 0's progress lines and summary on stderr
    tta: tuple[str, ...] = ()  # test-time steps per tile (rsadapt.tta)

    def scene_kwargs(self) -> dict[str, Any]:
        return dict(tile=self.tile, overlap=self.overlap, ramp=self.ramp, device=self.device, nodata=self.nodata,
                    lr_threshold=self.lr_threshold, tta=self.tta)

    def ledger_settings(self) -> dict[str, Any]:
        return dict(tile=self.tile, overlap=self.overlap, ramp=self.ramp, nodata=self.nodata,
                    lr_threshold=self.lr_threshold, **({"tta": ",".join(self.tta)} if self.tta else {}))


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, RsadaptError) else f"{type(exc).__name__}: {text}"


def report_failure(label: str, error: str) -> None:
    print(f"rsadapt: error: {label}: {error}", file=sys.stderr, flush=True)


def remove_stale_temps(folder: Path) -> None:
    """Temp files a killed run left in the output folder (accumulators, half-written TIFFs)."""
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        name = path.name
        if path.is_file() and ((name.startswith(".rsadapt-") and name.endswith(".f32")) or
                               (name.startswith(".") and name.endswith(".tmp"))):
            try:
                path.unlink()
            except OSError:
                pass


class Progress:
    """Rank 0's view of the run: polls the ledger for this run's entries, prints one line per finished item."""

    def __init__(self, ledger: Ledger, token: str, expected: list[str], total: int, what: str, show: bool) -> None:
        self.ledger, self.token, self.expected, self.total, self.what, self.show = \
            ledger, token, set(expected), total, what, show
        self.base = total - len(expected)  # done before this run
        self.seen: dict[str, dict] = {}
        self._tail = LedgerTail(ledger)
        self._lock = threading.Lock()  # one reader of the tail at a time: the poll thread or wait()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def poll(self) -> None:
        with self._lock:
            self._read()

    def _read(self) -> None:
        for row in self._tail.read():
            item = row["item"]
            if row.get("run") != self.token or item not in self.expected or item in self.seen:
                continue
            self.seen[item] = row
            if self.show:
                done = self.base + len(self.seen)
                failed = sum(r.get("status") != "done" for r in self.seen.values())
                tail = (f"{row.get('mpx', 0):.2f} Mpx in {row.get('seconds', 0):.1f} s" if row.get("status") == "done"
                        else f"FAILED: {row.get('error', '')}")
                print(f"rsadapt: [{done}/{self.total} {self.what}{f', {failed} failed' if failed else ''}] "
                      f"{row.get('label', item)} (rank {row.get('rank')}): {tail}", file=sys.stderr, flush=True)

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.poll()
            self._stop.wait(POLL_SECONDS)
        self.poll()

    def wait(self) -> dict[str, dict]:
        """Block until every expected item has an entry of this run (the other ranks may still be working;
        this rank's own entries are read at once)."""
        while True:
            self.poll()
            with self._lock:
                if len(self.seen) >= len(self.expected):
                    return dict(self.seen)
            time.sleep(POLL_SECONDS)
