"""Old name of :mod:`rsadapt.data.files` (kept for imports written before the rename)."""
from .files import (read_disparity_array, read_raster, write_disparity_tiff, write_kitti_png,  # noqa: F401
                    write_pfm, write_tiff)
