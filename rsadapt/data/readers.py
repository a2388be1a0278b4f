"""Old name of :mod:`rsadapt.data.openers` (kept for imports and entry points written before the rename)."""
from .openers import (IMAGE_EXTS, METADATA_FILE, US3D_CITIES, WHU_CITIES, WHU_SPLITS, city_from_name,  # noqa: F401
                      open_folder, open_list, open_us3d, open_whu)
