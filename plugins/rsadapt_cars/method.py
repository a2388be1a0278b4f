"""The ``rsadapt`` dense-matching method of CARS (registered through the ``cars.plugins`` entry point).

CARS (≥ 1.3) imports this module while ``import cars`` loads its plugins; the class below registers itself
with :class:`AbstractDenseMatchingMethod` under the short name ``rsadapt``, and a configuration chooses it
with ``dense_matching: {method: rsadapt, model: <zoo tag>}``. Per epipolar tile (:meth:`RsadaptMethod.run`,
in a CARS worker) it:

1. takes the configured bands of the left and right tiles (the application's ``used_band`` by default) and
   their validity (CARS's ``msk``, finite values, the classification bands CARS asks to mask);
2. reads CARS's per-pixel disparity interval (sparse matching / low-resolution DSM), clipped to the range
   the tile's margins were computed for, and shifts the right tile so that range lies inside the network's
   candidates (:func:`rsadapt_cars.matching.tile_shift`; a range wider than the network's is refused when
   the margins are computed, in CARS's main process, before any tile is resampled);
3. pads to the network's divisor and infers with :func:`rsadapt.predict` (the card's normalisation, TTA,
   the left-right check when ``lr_check``), loading the model once per process (:mod:`.runtime`);
4. returns CARS's sign (``d_cars = −d_rsadapt``) in CARS's own disparity dataset (built by CARS's
   ``create_disp_dataset`` from a Pandora-style result), with Pandora's validity bits: left nodata → bit 0,
   a match on right nodata or outside the tile → bit 1, masked classification → bit 6, a match outside the
   per-pixel interval or the network's candidates or failing the left-right check → mismatch (bit 9),
   occluded → occlusion (bit 8). rsadapt's confidence is the ambiguity layer (1 − confidence) when CARS
   asks for ambiguity; the performance map is declared empty.
"""
from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np
import xarray as xr
from cars.applications.dense_matching import dense_matching_algo as dm_algo
from cars.applications.dense_matching import dense_matching_wrappers as dm_wrappers
from cars.applications.dense_matching.methods.abstract_dense_matching_method import AbstractDenseMatchingMethod
from cars.core import constants as cst
from cars.core import inputs, tiling
from cars.core.cars_logging import logger
from cars.data_structures import cars_dataset
from pandora.constants import Criteria

from . import METHOD_NAME, runtime
from .matching import RangeRefused, match_tile, model_span, network_bands, rsadapt_to_cars, tile_shift
from .options import OptionError, check_options, json_schema, model_in_chans, threads_for

# Peak memory of a forward pass over the lower bound rsadapt.predict.cost_volume_bytes gives (hmsmnet_lite on
# 1024²: 408 MB measured for a 96 MB bound), with room to spare: what "tile_size: auto" sizes tiles with.
MEMORY_FACTOR = 6.0
# CARS's default margin for fusing the right classification onto the left (Pandora method's default).
CLASSIFICATION_FUSION_MARGIN = 5
AMBIGUITY_INDICATOR = "confidence_from_ambiguity.cars_1"
_SAID = {"performance_map": False}  # notes logged once per process


class Margins(NamedTuple):
    """The receptive reach on each side, as CARS's ``get_margins`` reads it (Pandora's Margins fields)."""

    left: int
    up: int
    right: int
    down: int


class RsadaptLoader:
    """What CARS asks of a dense-matching method's ``loader``: the configuration it records in its used
    configuration (``loader_conf``) and the check of the inputs' bands and nodata against it."""

    def __init__(self, record: dict) -> None:
        self.conf = {METHOD_NAME: copy.deepcopy(record)}

    def get_conf(self) -> dict:
        return copy.deepcopy(self.conf)

    def check_conf(self, corr_cfg, nodata_left, nodata_right, bands_left, bands_right, values_classif_left=None,
                   values_classif_right=None):
        conf = copy.deepcopy(corr_cfg) if corr_cfg else self.get_conf()
        bands = conf[METHOD_NAME]["bands"]
        for side, available in (("left", bands_left), ("right", bands_right)):
            missing = [b for b in bands if b not in list(available)]
            if missing:
                key = "bands" if conf[METHOD_NAME]["bands_given"] else "used_band"
                value = bands if key == "bands" else bands[0]
                raise OptionError(f"dense_matching.{key}={value!r} (method {METHOD_NAME}): the {side} image has no "
                                  f"band {', '.join(missing)} (its bands: {', '.join(map(str, available))})")
        conf["input"] = {"nodata_left": nodata_left, "nodata_right": nodata_right, "bands_left": list(bands_left),
                         "bands_right": list(bands_right)}
        return conf

    def open_optimal_conf(self, *_args):  # pandora_auto's land-cover configurations: not this method's
        raise OptionError(f"dense_matching.method={METHOD_NAME!r}: no land-cover configuration to open")


class RsadaptMethod(AbstractDenseMatchingMethod, short_name=[METHOD_NAME]):
    """rsadapt's networks as a CARS dense-matching method (module docstring)."""

    # the short names of this class (a subclass registering other names lists them here too)
    names: tuple[str, ...] = (METHOD_NAME,)

    def __init__(self, conf=None):
        super().__init__(conf=conf)
        conf = dict(conf or {})
        used, info = check_options(conf, self.names)
        self.info = info
        self.used_band = conf.get("used_band", "b0")
        self.bands = list(used["bands"]) if used["bands"] is not None else [self.used_band]
        self.in_chans = model_in_chans(used, info)
        if info.normalization in ("dataset", "imagenet") and used["bit_depth"] is None and info.bit_depth:
            logger.warning(f"rsadapt: {info.name} normalises with fixed statistics of {info.bit_depth}-bit images; "
                           f"set dense_matching.bit_depth to the images' bit depth (12 for Pléiades) to stretch them")
        # the bands CARS must resample for us (the application reads its required_bands from this merge)
        required = list(conf.get("required_bands") or ["b0"])
        used["required_bands"] = required + [b for b in self.bands if b not in required]
        self.used_config = used
        self.schema = json_schema()
        self.schema["required_bands"] = [str]
        self.options = {k: v for k, v in used.items() if k not in ("method", "required_bands")}
        self.loader = RsadaptLoader({"model": info.name, "arch": info.arch, "disp_range": list(info.disp_range),
                                     "bands": self.bands, "bands_given": used["bands"] is not None,
                                     "in_chans": self.in_chans, "device": used["device"], "tta": used["tta"],
                                     "lr_check": used["lr_check"], "margin": used["margin"],
                                     "tile_size": used["tile_size"]})
        self.corr_config = self.loader.get_conf()
        self._reach: int | None = None
        if used["performance_map_method"] and not _SAID["performance_map"]:
            _SAID["performance_map"] = True
            logger.info(f"rsadapt: no performance map ({', '.join(used['performance_map_method'])} asked for): the "
                        f"rsadapt method has no risk or interval bounds; output.auxiliary.ambiguity gives "
                        f"1 - rsadapt's confidence")

    # -- the model (loaded lazily, once per process) ------------------------------------------------------
    def model(self):
        runtime.set_threads(threads_for(self.options["threads"]))
        return runtime.get_model(self.info.name, in_chans=self.in_chans if self.in_chans != self.info.in_chans
                                 else None, bit_depth=self.options["bit_depth"], device=self.options["device"],
                                 log=logger.info)

    def reach(self) -> int:
        """The margin (px) a tile needs on each side for the network's context, beyond the disparity range."""
        if self._reach is None:
            margin = self.options["margin"]
            if margin == "auto":
                margin = runtime.receptive_reach(self.info.name, self.model(), self.options["device"])
                if margin >= runtime.REACH_PROBE // 2:
                    logger.info(f"rsadapt: {self.info.name} has a global operation (its reach is the whole "
                                f"{runtime.REACH_PROBE}-px probe): margin {margin} px; set dense_matching.margin to "
                                f"trade exactness for speed")
                else:
                    logger.info(f"rsadapt: receptive reach of {self.info.name}: {margin} px")
            self._reach = int(margin)
        return self._reach

    @staticmethod
    def to_cars(disparity: np.ndarray) -> np.ndarray:
        """CARS's sign of an rsadapt disparity."""
        return rsadapt_to_cars(disparity)

    # -- what CARS asks of a method -----------------------------------------------------------------------
    def get_method(self):
        return self.used_config["method"]

    def get_performance_map_parameters(self):
        # no risk / interval bounds: the triangulation generates no performance map
        return {"performance_map_method": [], "perf_ambiguity_threshold": 0.6}

    def get_optimal_tile_size(self, disp_range_grid, max_ram_per_worker, min_epi_tile_size, max_epi_tile_size,
                              local_disp_grid_step, epipolar_tile_margin_in_percent):
        size = self.options["tile_size"]
        if size == "auto":
            size = self._auto_tile_size(disp_range_grid, max_ram_per_worker, min_epi_tile_size, max_epi_tile_size)
        logger.info(f"rsadapt: epipolar tiles of {size} px")

        def local_tile_optimal_size_fun(_local_disp_min, _local_disp_max):
            # (local size, global size, range to crop to): ranges are never cropped, they are shifted
            return size, size, None

        return size, local_tile_optimal_size_fun

    def _auto_tile_size(self, _disp_range_grid, max_ram_per_worker, min_size, max_size) -> int:
        from rsadapt.predict import cost_volume_bytes

        model = self.model()
        lo, hi = model_span(model.disp_range)
        # a tile's margins hold the reach and its disparity range (at most the network's: wider ones are refused)
        border = 2 * (self.reach() + (hi - lo))
        budget = float(max_ram_per_worker) * 2 ** 20 / MEMORY_FACTOR
        size = int(max_size)
        while size > min_size and cost_volume_bytes(model.disp_range, size + border, size + border) > budget:
            size = max(int(size * 0.9), int(min_size))
        return size

    def get_margins_fun(self, grid_left, disp_range_grid, min_elevation_offset, max_elevation_offset):
        grid_min, _ = inputs.rasterio_read_as_array(disp_range_grid["grid_min_path"])
        grid_max, _ = inputs.rasterio_read_as_array(disp_range_grid["grid_max_path"])
        ratio = grid_left["disp_to_alt_ratio"]
        # the user's elevation offsets replace the range, as for CARS's Pandora method
        if min_elevation_offset is not None:
            grid_min[:, :] = min_elevation_offset / ratio
        if max_elevation_offset is not None:
            grid_max[:, :] = max_elevation_offset / ratio
        reach = self.reach()
        margins = Margins(reach, reach, reach, reach)
        disp_range = tuple(self.model().disp_range)
        step_row, step_col = disp_range_grid["step_row"], disp_range_grid["step_col"]
        row_range, col_range = disp_range_grid["row_range"], disp_range_grid["col_range"]
        name = self.info.name

        def margins_wrapper(row_min, row_max, col_min, col_max):
            disp_min, disp_max = tiling.compute_local_disp_range_from_grids(
                row_min, row_max, col_min, col_max, grid_min, grid_max, step_row, step_col, row_range, col_range)
            what = f"epipolar rows {int(row_min)}-{int(row_max)}, columns {int(col_min)}-{int(col_max)}"
            try:
                tile_shift(disp_min, disp_max, disp_range, what=what, model=name)
            except RangeRefused as exc:
                raise RangeRefused(f"dense_matching (method {METHOD_NAME}, model={name!r}): {exc}") from None
            return dm_wrappers.get_margins(margins, disp_min, disp_max)

        return margins_wrapper

    def run(self, left_image_object: xr.Dataset, right_image_object: xr.Dataset, disp_range_grid, saving_info=None,
            compute_disparity_masks=False, crop_with_range=None, left_overlaps=None, margins_to_keep=0,
            texture_bands=None, classif_bands_to_mask=None, used_band="b0"):
        left, right = left_image_object, right_image_object
        grid = disp_range_grid.data if hasattr(disp_range_grid, "data") else disp_range_grid
        if left.sizes[cst.ROW] != right.sizes[cst.ROW] or left.sizes[cst.COL] != right.sizes[cst.COL]:
            raise RuntimeError(f"rsadapt: left and right epipolar tiles differ in size: "
                               f"{left.sizes[cst.ROW]}x{left.sizes[cst.COL]} vs "
                               f"{right.sizes[cst.ROW]}x{right.sizes[cst.COL]}")
        bands = self.bands if self.used_config["bands"] is not None else [used_band]
        mask_band = used_band if used_band in list(left.coords[cst.BAND_IM].values) else bands[0]

        # CARS's per-pixel interval, clipped to the range the margins of this tile were computed for
        grid_min, grid_max = dm_algo.compute_disparity_grid(grid, left, right, mask_band, False)
        lo, hi = int(left.attrs[cst.EPI_DISP_MIN]), int(left.attrs[cst.EPI_DISP_MAX])
        grid_min = np.clip(grid_min, lo, hi).astype(np.float32)
        grid_max = np.clip(grid_max, lo, hi).astype(np.float32)

        model = self.model()
        shift = tile_shift(lo, hi, model.disp_range, what=f"the tile at {left.attrs.get(cst.ROI)}",
                           model=self.info.name)
        left_img, left_valid = _bands_and_validity(left, bands)
        right_img, right_valid = _bands_and_validity(right, bands)
        masked_by_classif = np.zeros(left_valid.shape, bool)
        if cst.EPI_CLASSIFICATION in left and classif_bands_to_mask not in (None, []):
            classif = left[cst.EPI_CLASSIFICATION].sel(band_classif=classif_bands_to_mask).values
            masked_by_classif = np.any(classif != 0, axis=0)
        result = match_tile(model, network_bands(left_img, model.in_chans), network_bands(right_img, model.in_chans),
                            left_valid & ~masked_by_classif, right_valid, grid_min, grid_max, shift=shift,
                            tta=self.options["tta"], lr_check=self.options["lr_check"],
                            confidence=self.options["generate_ambiguity"], device=self.options["device"],
                            to_cars=self.to_cars)
        logger.debug(f"rsadapt: tile {left.attrs.get(cst.ROI)}: range [{lo}, {hi}] (CARS sign), right tile shifted "
                     f"by {shift} px, {result.valid.mean():.1%} valid")

        validity = np.zeros(result.disparity.shape, np.uint16)
        validity[result.left_nodata & ~masked_by_classif] |= int(Criteria.PANDORA_MSK_PIXEL_LEFT_NODATA_OR_BORDER)
        validity[masked_by_classif] |= int(Criteria.PANDORA_MSK_PIXEL_IN_VALIDITY_MASK_LEFT)
        validity[result.right_nodata | result.outside_tile] |= \
            int(Criteria.PANDORA_MSK_PIXEL_RIGHT_NODATA_OR_DISPARITY_RANGE_MISSING)
        validity[result.outside_grid | result.outside_model | result.lr_inconsistent] |= \
            int(Criteria.PANDORA_MSK_PIXEL_MISMATCH)
        validity[result.occluded] |= int(Criteria.PANDORA_MSK_PIXEL_OCCLUSION)

        coords = {cst.ROW: left.coords[cst.ROW].values, cst.COL: left.coords[cst.COL].values}
        matched = xr.Dataset({"disparity_map": ((cst.ROW, cst.COL), result.disparity),
                              "validity_mask": ((cst.ROW, cst.COL), validity)}, coords=coords)
        if result.confidence is not None:
            matched["confidence_measure"] = xr.DataArray(result.confidence[..., None],
                                                         dims=(cst.ROW, cst.COL, "indicator"),
                                                         coords={**coords, "indicator": [AMBIGUITY_INDICATOR]})
        disp_dataset = dm_wrappers.create_disp_dataset(
            matched, _one_band_mask(left, mask_band), _one_band_mask(right, mask_band),
            compute_disparity_masks=compute_disparity_masks, disp_min_grid=grid_min, disp_max_grid=grid_max,
            cropped_range=None, margins_to_keep=margins_to_keep,
            classification_fusion_margin=CLASSIFICATION_FUSION_MARGIN, texture_bands=texture_bands,
            filter_incomplete_disparity_range=True)
        cars_dataset.fill_dataset(disp_dataset, saving_info=saving_info,
                                  window=cars_dataset.get_window_dataset(left),
                                  profile=cars_dataset.get_profile_rasterio(left),
                                  attributes={cst.CROPPED_DISPARITY_RANGE: False}, overlaps=left_overlaps)
        return disp_dataset


def _bands_and_validity(dataset: xr.Dataset, bands: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """C×H×W float32 values of ``bands`` and the H×W pixels valid in all of them (CARS's msk, finite)."""
    have = list(dataset.coords[cst.BAND_IM].values)
    missing = [b for b in bands if b not in have]
    if missing:
        raise OptionError(f"dense_matching.bands={bands!r} (method {METHOD_NAME}): the epipolar tile has no band "
                          f"{', '.join(missing)} (its bands: {', '.join(map(str, have))})")
    image = dataset[cst.EPI_IMAGE].sel(band_im=bands).values.astype(np.float32)
    valid = np.all(np.isfinite(image), axis=0)
    if cst.EPI_MSK in dataset:
        valid_value = dataset.attrs.get(cst.EPI_VALID_PIXELS, 0)
        valid &= np.all(dataset[cst.EPI_MSK].sel(band_im=bands).values == valid_value, axis=0)
    nodata = dataset.attrs.get("no_data_img")
    if nodata is not None and np.isfinite(nodata):
        valid &= ~np.all(image == nodata, axis=0)
    return image, valid


def _one_band_mask(dataset: xr.Dataset, band: str) -> xr.Dataset:
    """A copy of ``dataset`` whose ``msk`` is the one of ``band`` (what CARS's create_disp_dataset reads)."""
    out = dataset.copy()
    if cst.EPI_MSK in out and cst.BAND_IM in out[cst.EPI_MSK].dims:
        mask = out[cst.EPI_MSK].sel(band_im=band, drop=True)
        out = out.drop_vars([cst.EPI_MSK])
        out[cst.EPI_MSK] = mask
    return out


__all__ = ["RsadaptMethod", "RsadaptLoader", "Margins", "model_span"]
