"""Image and disparity I/O: TIFF/GeoTIFF, JPEG2000/NITF/VRT (GDAL), PNG/JPEG, PFM, KITTI PNG, NPZ; previews;
windowed reads; tiled (cloud-optimized) GeoTIFF output keeping CRS, transform, RPCs and metadata.

Images come back as H×W×C arrays in their stored dtype; disparities as float32 H×W with NaN wherever
invalid. Every bad input raises :class:`rsadapt.errors.RsadaptError` naming the file.
"""
from __future__ import annotations

from .gdal import GeoTiffWriter, write_geotiff
from .pfm import read_pfm, write_pfm
from .png import read_kitti_png, write_kitti_png, write_png
from .preview import colorize, save_disparity_png
from .raster import Raster, open_raster
from .formats import image_info, read_disparity, read_image, read_numpy
from .tiff import (GEO_TAGS, ImageInfo, georef_extratags, read_georef, read_tiff, write_disparity_tiff,
                   write_tiff)

__all__ = ["read_image", "image_info", "ImageInfo", "read_disparity", "read_numpy", "read_tiff", "write_tiff",
           "write_disparity_tiff", "read_georef", "georef_extratags", "GEO_TAGS", "read_pfm", "write_pfm",
           "read_kitti_png", "write_kitti_png", "write_png", "save_disparity_png", "colorize", "open_raster",
           "Raster", "GeoTiffWriter", "write_geotiff"]
