"""Weighted sums of tiles and their blend. :meth:`rsadapt.predict.tiling.TiledPredictor.run` hands each tile's
``weighted`` prediction of a view and its ``weights`` to an accumulator; :func:`blended` divides the sums.

- :class:`BandSums`: rows ``[top, bottom)`` in memory (a whole in-memory pair, or one band of a scene
  shared between processes);
- :class:`MemmapAccumulator`: a whole scene in float32 memory maps in hidden temp files, mapped one tile
  row at a time (memory bounded by one row of tiles).

Both add the same float32 values in the same (tile) order, so each pixel's sum has the same bits whichever
holds it. The weights are summed with the left view, which every tile has.
"""
from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

import numpy as np

from ..utils import OutputError, os_reason

VIEWS = ("left", "right", "confidence")  # what the tiler predicts: both views' disparities, the network's confidence


def blended(total: np.ndarray | None, weights: np.ndarray, has_data: np.ndarray) -> np.ndarray:
    """``total / weights`` as float32, NaN where no tile counted (weights <= 0) or the view holds no data;
    ``total`` None: no tile of that view (zeros)."""
    if total is None:
        total = np.zeros(weights.shape, np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = total / weights
    d[(weights <= 0) | ~has_data] = np.nan
    return d


class _Sums:
    """What every accumulator does with a tile: its rows inside ``[top, bottom)`` added to the view's map,
    and its weights to the weights when the view is the left one."""

    top = 0
    bottom = 0

    def _takes(self, view: str) -> bool:
        return True

    def _rows(self, name: str, y0: int, y1: int) -> np.ndarray:
        """The writable map of ``name`` over scene rows ``[y0, y1)``."""
        raise NotImplementedError

    def __call__(self, view: str, y0: int, y1: int, x0: int, x1: int, weighted: np.ndarray,
                 weights: np.ndarray) -> None:
        lo, hi = max(y0, self.top), min(y1, self.bottom)
        if lo >= hi or not self._takes(view):
            return
        self._rows(view, lo, hi)[:, x0:x1] += weighted[lo - y0:hi - y0]
        if view == "left":
            self._rows("weights", lo, hi)[:, x0:x1] += weights[lo - y0:hi - y0]


class BandSums(_Sums):
    """Weighted sums of scene rows ``[top, bottom)`` in memory: a float32 map per view that received a
    tile, allocated at its first tile."""

    def __init__(self, top: int, bottom: int, width: int) -> None:
        self.top, self.bottom, self.width = top, bottom, width
        self.maps: dict[str, np.ndarray] = {}

    def _rows(self, name: str, y0: int, y1: int) -> np.ndarray:
        if name not in self.maps:
            self.maps[name] = np.zeros((self.bottom - self.top, self.width), np.float32)
        return self.maps[name][y0 - self.top:y1 - self.top]

    def sums(self) -> dict[str, np.ndarray]:
        """``{"weights", view...}``: the weights (zeros where no tile counted) and every view that received tiles."""
        if "weights" not in self.maps:
            self.maps["weights"] = np.zeros((self.bottom - self.top, self.width), np.float32)
        return self.maps


def _allocate(fd: int, size: int) -> None:
    """Reserve ``size`` zero bytes on disk: a memory map of a sparse file dies of SIGBUS (no message) when
    the disk fills up mid-run; reserved blocks fail here instead, with ENOSPC, before any work."""
    if size == 0:
        return
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        if exc.errno not in (getattr(errno, "EOPNOTSUPP", 95), errno.EINVAL):  # not supported here
            raise
        os.ftruncate(fd, size)
    except AttributeError:  # no posix_fallocate on this platform
        os.ftruncate(fd, size)


class MemmapAccumulator(_Sums):
    """Weighted sums of each view and the shared weight sum, on disk; tiles must arrive row by row."""

    def __init__(self, folder: Path, height: int, width: int, views: tuple[str, ...]) -> None:
        self.height, self.width = height, width
        self.bottom = height
        self.paths: dict[str, str] = {}
        self.received: set[str] = set()
        self._band: tuple[int, int] | None = None
        self._maps: dict[str, np.memmap] = {}
        try:
            for name in (*views, "weights"):
                fd, path = tempfile.mkstemp(prefix=f".rsadapt-{name}-", suffix=".f32", dir=folder)
                self.paths[name] = path
                try:
                    _allocate(fd, height * width * 4)
                finally:
                    os.close(fd)
        except OSError as exc:
            self.remove()
            raise OutputError(f"cannot create the {height}x{width} prediction buffers in {folder}: "
                              f"{os_reason(exc)}") from None

    def band(self, name: str, y0: int, y1: int, mode: str = "r+") -> np.memmap:
        return np.memmap(self.paths[name], dtype=np.float32, mode=mode, offset=y0 * self.width * 4,
                         shape=(y1 - y0, self.width))

    def _takes(self, view: str) -> bool:
        return view in self.paths

    def _rows(self, name: str, y0: int, y1: int) -> np.ndarray:
        if self._band != (y0, y1):
            self._release()
            self._maps = {n: self.band(n, y0, y1) for n in self.paths}
            self._band = (y0, y1)
        self.received.add(name)
        return self._maps[name]

    def _release(self) -> None:
        for m in self._maps.values():
            m.flush()
        self._maps = {}  # unmapping drops the pages from this process's resident set
        self._band = None

    def sums(self, y0: int, y1: int, views=None) -> dict[str, np.ndarray]:
        """In-memory copies of rows ``[y0, y1)`` of the weights and of every view that received tiles
        (``views``: of these only)."""
        return {name: np.array(self.band(name, y0, y1, "r")) for name in self.paths
                if name == "weights" or (name in self.received and (views is None or name in views))}

    def finish(self) -> None:
        self._release()

    def remove(self) -> None:
        self._release()
        for path in self.paths.values():
            if os.path.exists(path):
                os.unlink(path)
