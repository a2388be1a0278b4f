"""Write generated pairs in the US3D layout, readable again with ``us3d:DIR``."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ...utils import atomic_write_text
from ..files import write_disparity_tiff, write_tiff
from ..openers import METADATA_FILE
from .generator import Realism, generate_pair
from .presets import REGIONS

US3D_NODATA = -999.0


def tile_name(region: str, sensor: str, seed: int) -> str:
    return f"{REGIONS[region].code}_{sensor.upper()}_{seed:06d}"


def write_us3d(out: str | Path, *, region: str, sensor: str | None, n: int, size: int, seed: int,
               realism: Realism | None = None, msi: bool = True, sensor_changes: dict | None = None,
               progress=None) -> Path:
    """``<TILE>_LEFT_RGB.tif``, ``_RIGHT_RGB.tif``, ``_LEFT_DSP.tif``, ``_RIGHT_DSP.tif`` (float32,
    nodata −999), ``_LEFT_OCC.tif`` (uint8, 1 = occluded) and, for multispectral sensors, ``_LEFT_MSI`` /
    ``_RIGHT_MSI``; plus ``rsadapt_metadata.json`` with each tile's region, sensor and geometry."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tiles, bit_depth, msi_bit_depth = {}, None, None
    for i in range(n):
        pair = generate_pair(region, sensor, size, seed + i, realism, msi=msi, sensor_changes=sensor_changes)
        name = tile_name(pair.region, pair.sensor.name, seed + i)
        write_tiff(out / f"{name}_LEFT_RGB.tif", pair.left)
        write_tiff(out / f"{name}_RIGHT_RGB.tif", pair.right)
        for suffix, disp in (("LEFT_DSP", pair.disp), ("RIGHT_DSP", pair.disp_right)):
            write_disparity_tiff(out / f"{name}_{suffix}.tif", disp, nodata=US3D_NODATA)
        write_tiff(out / f"{name}_LEFT_OCC.tif", pair.occlusion.astype(np.uint8))
        if pair.msi_left is not None:
            write_tiff(out / f"{name}_LEFT_MSI.tif", pair.msi_left)
            write_tiff(out / f"{name}_RIGHT_MSI.tif", pair.msi_right)
            msi_bit_depth = 11
        tiles[name] = {"city": pair.region, "sensor": pair.sensor.label, **pair.info}
        bit_depth = pair.sensor.bit_depth if bit_depth in (None, pair.sensor.bit_depth) else 0
        if progress is not None:
            progress(i + 1, n)
    meta = {"generator": "rsadapt.data.synth", "region": region, "sensor": sensor, "n": n, "size": size,
            "seed": seed, "realism": vars(realism or Realism()), "sensor_changes": sensor_changes or {},
            "nodata": US3D_NODATA, "bit_depth": bit_depth or None, "msi_bit_depth": msi_bit_depth, "tiles": tiles}
    atomic_write_text(out / METADATA_FILE, json.dumps(meta, indent=1))
    return out
