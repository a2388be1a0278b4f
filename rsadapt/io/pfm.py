"""Portable Float Map (SceneFlow, Middlebury): ``PF`` (3 channels) or ``Pf`` (1 channel), then
``width height``, then a scale whose sign gives the byte order (negative = little-endian), then rows of
float32 stored bottom-up."""
from __future__ import annotations

import os

import numpy as np

from ..errors import RsadaptError
from ..utils import atomic_write_bytes
from ._common import existing_file, output_path


def _read_header_line(fh, path, what: str) -> bytes:
    line = fh.readline(256)
    if not line or not line.endswith(b"\n"):
        raise RsadaptError(f"bad PFM header in {path}: missing {what} line")
    return line.strip()


def read_pfm_header(fh, path) -> tuple[int, int, int, str]:
    """``(height, width, channels, byte order '<' or '>')``; leaves ``fh`` at the first pixel byte."""
    magic = _read_header_line(fh, path, "magic")
    if magic not in (b"PF", b"Pf"):
        raise RsadaptError(f"bad PFM header in {path}: magic {magic[:16]!r}, expected 'PF' or 'Pf'")
    channels = 3 if magic == b"PF" else 1
    dims = _read_header_line(fh, path, "size").split()
    try:
        width, height = (int(v) for v in dims)
    except ValueError:
        raise RsadaptError(f"bad PFM header in {path}: size {b' '.join(dims)[:32]!r}, expected 'width height'") from None
    if width <= 0 or height <= 0:
        raise RsadaptError(f"bad PFM header in {path}: size {width}x{height}")
    scale_text = _read_header_line(fh, path, "scale")
    try:
        scale = float(scale_text)
    except ValueError:
        raise RsadaptError(f"bad PFM header in {path}: scale {scale_text[:32]!r} is not a number") from None
    if scale == 0 or not np.isfinite(scale):
        raise RsadaptError(f"bad PFM header in {path}: scale {scale_text.decode(errors='replace')} must be non-zero")
    return height, width, channels, "<" if scale < 0 else ">"


def read_pfm(path) -> np.ndarray:
    """H×W (1 channel) or H×W×3 float32, top row first."""
    p = existing_file(path)
    with open(p, "rb") as fh:
        height, width, channels, order = read_pfm_header(fh, p)
        count = height * width * channels
        have = (os.fstat(fh.fileno()).st_size - fh.tell()) // 4
        if have < count:  # checked before anything the size of the header's claim is allocated
            raise RsadaptError(f"truncated PFM {p}: its header declares {width}x{height}x{channels} "
                               f"({count} values) but the file holds {have}")
        data = np.frombuffer(fh.read(count * 4), dtype=f"{order}f4")
    if data.size != count:
        raise RsadaptError(f"truncated PFM {p}: {data.size} of {count} values")
    shape = (height, width, channels) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path, data, *, little_endian: bool = True) -> None:
    """Write H×W / H×W×1 (``Pf``) or H×W×3 (``PF``) float32; scale ±1 by byte order."""
    if type(data).__module__.startswith("torch"):
        data = data.detach().cpu().numpy()
    a = np.asarray(data, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[0] == 1 and a.shape[2] != 3:
        a = a[0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise RsadaptError(f"write_pfm({path}): expected H×W or H×W×3, got shape {a.shape}")
    order = "<" if little_endian else ">"
    header = f"{'PF' if a.ndim == 3 else 'Pf'}\n{a.shape[1]} {a.shape[0]}\n{-1.0 if little_endian else 1.0}\n"
    body = np.ascontiguousarray(np.flipud(a), dtype=f"{order}f4").tobytes()
    atomic_write_bytes(output_path(path), header.encode("ascii") + body)
