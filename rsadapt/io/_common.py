"""Path checks and format dispatch shared by the readers and writers."""
from __future__ import annotations

from pathlib import Path

from ..errors import RsadaptError

TIFF_SUFFIXES = (".tif", ".tiff")
PNG_SUFFIXES = (".png",)
JPEG_SUFFIXES = (".jpg", ".jpeg")
PFM_SUFFIXES = (".pfm",)
NUMPY_SUFFIXES = (".npz", ".npy")
# Read by GDAL (rasterio): JPEG2000 (Pléiades, Sentinel-2), NITF (WorldView, military), VRT mosaics and band
# stacks, ERDAS Imagine, DigitalGlobe tile lists.
GDAL_SUFFIXES = (".jp2", ".j2k", ".ntf", ".nitf", ".vrt", ".img", ".til")
IMAGE_SUFFIXES = TIFF_SUFFIXES + PNG_SUFFIXES + JPEG_SUFFIXES + PFM_SUFFIXES + NUMPY_SUFFIXES + GDAL_SUFFIXES


def existing_file(path) -> Path:
    """``path`` as a Path; RsadaptError naming it when it is missing or not a file."""
    p = Path(path)
    if not p.exists():
        raise RsadaptError(f"file not found: {p}")
    if not p.is_file():
        raise RsadaptError(f"not a file: {p}")
    return p


def suffix_of(path, allowed: tuple[str, ...] = IMAGE_SUFFIXES, what: str = "image") -> str:
    """Lower-case extension of ``path``; RsadaptError naming the file when it is not one of ``allowed``."""
    suffix = Path(path).suffix.lower()
    if suffix not in allowed:
        raise RsadaptError(f"unsupported {what} extension {suffix or '(none)'!r} for {path} "
                           f"(expected one of {', '.join(allowed)})")
    return suffix


def output_path(path) -> Path:
    """``path`` with its folder created (a one-line OutputError naming it when that is impossible)."""
    from ..utils import ensure_folder

    p = Path(path)
    ensure_folder(p.parent)
    return p
