"""PNG / JPEG through OpenCV (returned RGB, never BGR), KITTI 16-bit disparity PNGs, and PNG headers."""
from __future__ import annotations

import struct

import cv2
import numpy as np

from ..errors import RsadaptError
from ..utils import atomic_write_bytes
from ._common import existing_file, output_path

KITTI_SCALE = 256.0
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels as decoded (palette -> RGB)


def read_cv2_image(path) -> np.ndarray:
    """H×W×C in the stored dtype (uint8 / uint16), channels in RGB(A) order."""
    p = existing_file(path)
    buf = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise RsadaptError(f"cannot decode image {p} (corrupt or not a PNG/JPEG)")
    if img.ndim == 2:
        return img[:, :, None]
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def png_header(path) -> tuple[int, int, int, int]:
    """``(height, width, channels, bit_depth)`` from the IHDR chunk, without decoding pixels."""
    p = existing_file(path)
    with open(p, "rb") as fh:
        head = fh.read(33)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise RsadaptError(f"not a PNG file: {p}")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    if colour_type not in _PNG_CHANNELS:
        raise RsadaptError(f"PNG {p} has unknown colour type {colour_type}")
    return height, width, _PNG_CHANNELS[colour_type], 8 if colour_type == 3 else bit_depth


def read_kitti_png(path) -> np.ndarray:
    """KITTI disparity: uint16 / 256 as float32 H×W, 0 (no LiDAR return) as NaN."""
    img = read_cv2_image(path)
    if img.dtype != np.uint16 or img.shape[2] != 1:
        raise RsadaptError(f"KITTI disparity PNG {path} must be 1-band 16-bit, got {img.shape[2]}-band {img.dtype}")
    raw = img[:, :, 0]
    disp = raw.astype(np.float32) / np.float32(KITTI_SCALE)
    disp[raw == 0] = np.nan
    return disp


def write_kitti_png(path, disp) -> None:
    """Write H×W disparity as KITTI 16-bit PNG (round(d·256)); NaN/inf and d ≤ 0 become 0 = nodata
    (the format cannot hold negative or zero disparities — use TIFF/PFM for signed maps)."""
    if type(disp).__module__.startswith("torch"):
        disp = disp.detach().cpu().numpy()
    d = np.asarray(disp, dtype=np.float64)
    d = d.reshape([s for s in d.shape if s != 1]) if d.ndim > 2 else d
    if d.ndim != 2:
        raise RsadaptError(f"write_kitti_png({path}): expected an H×W disparity, got shape {np.shape(disp)}")
    finite = np.isfinite(d)
    too_big = finite & (d * KITTI_SCALE > 65535)
    if too_big.any():
        raise RsadaptError(f"write_kitti_png({path}): disparity {d[too_big].max():.1f} exceeds the format's 255.99")
    raw = np.where(finite & (d > 0), np.round(d * KITTI_SCALE), 0).astype(np.uint16)
    write_png(path, raw)


def write_png(path, image: np.ndarray) -> None:
    """H×W or H×W×{1,3,4} uint8/uint16 in RGB(A) order."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    ok, encoded = cv2.imencode(".png", img)
    if not ok:
        raise RsadaptError(f"cannot encode PNG {path} (shape {image.shape}, dtype {image.dtype})")
    atomic_write_bytes(output_path(path), encoded.tobytes())
