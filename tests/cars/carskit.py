"""CARS runs of the shared Gizeh pair and DSM comparisons, for the pipeline tests of plugins/rsadapt_cars."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
GIZEH = ROOT.parent / "shared" / "data" / "cars-gizeh"
REFERENCE_DSM = GIZEH / "reference" / "dsm_cars_pandora.tif"
HERE = Path(__file__).resolve().parent


def require_gizeh() -> Path:
    if not (GIZEH / "img1_crop.tif").is_file() or not REFERENCE_DSM.is_file():
        pytest.skip(f"shared data not available: {GIZEH} (only present beside the project checkout)")
    return GIZEH


# -- CARS configurations of the Gizeh pair ---------------------------------------------------------------
# Sparse matching widens its disparity range by 500 m below and 1000 m above what the tie points saw
# ([-174, 94] px on this pair, 268 px): wider than hmsmnet_lite.us3d's 95 px. 100 m each way (16 px at
# 6.19 m/px) keeps the pair's [-11, 13] px with room to spare: [-28, 29] px.
NARROW_SPARSE_RANGE = {"tie_points": {"applications": {"all": {"sparse_matching": {
    "disparity_bounds_estimation": {"lower_margin": 100, "upper_margin": 100}}}}}}


def gizeh_config(out_dir: Path, *, dense_matching: dict | None = None, orchestrator: dict | None = None,
                 narrow: bool = True, pipeline: list | None = None, auxiliary: dict | None = None) -> dict:
    """A CARS configuration of the Gizeh pair writing into ``out_dir``."""
    sensors = {name: {"image": str(GIZEH / f"{stem}.tif"), "geomodel": str(GIZEH / f"{stem}.geom")}
               for name, stem in (("left", "img1_crop"), ("right", "img2_crop"))}
    conf: dict = {"input": {"sensors": sensors, "pairing": [["left", "right"]]},
                  "output": {"directory": str(out_dir)}}
    if auxiliary:
        conf["output"]["auxiliary"] = dict(auxiliary)
    if dense_matching is not None:
        conf["surface_modeling"] = {"applications": {"all": {"dense_matching": dense_matching}}}
    if narrow:
        conf.update(json.loads(json.dumps(NARROW_SPARSE_RANGE)))
    if orchestrator is not None:
        conf["orchestrator"] = orchestrator
    if pipeline is not None:
        conf["pipeline"] = pipeline
    return conf


class CarsRun:
    """One ``cars CONF`` subprocess (started at once; :meth:`result` waits for it)."""

    def __init__(self, name: str, conf: dict, work: Path, runner: list[str] | None = None) -> None:
        self.name = name
        self.dir = work / name
        self.dir.mkdir(parents=True, exist_ok=True)
        conf = json.loads(json.dumps(conf))
        conf["output"]["directory"] = str(self.dir / "out")
        self.conf_path = self.dir / "conf.json"
        self.conf_path.write_text(json.dumps(conf, indent=1))
        self.log_path = self.dir / "cars.log"
        command = (runner or [str(Path(sys.executable).with_name("cars"))]) + [str(self.conf_path), "--logtype",
                                                                                "plain"]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.start = time.perf_counter()
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(command, stdout=self._log, stderr=subprocess.STDOUT, cwd=self.dir, env=env)
        self.seconds: float | None = None

    def result(self, timeout: float = 1200) -> "CarsRun":
        if self.seconds is None:
            try:
                self.proc.wait(timeout=timeout)
            finally:
                if self.proc.poll() is None:
                    self.proc.kill()
                    self.proc.wait()
                self._log.close()
            self.seconds = time.perf_counter() - self.start
        return self

    @property
    def returncode(self) -> int:
        return self.result().proc.returncode

    @property
    def log(self) -> str:
        return self.result().log_path.read_text(errors="replace")

    @property
    def dsm(self) -> Path:
        return self.dir / "out" / "dsm" / "dsm.tif"

    @property
    def ambiguity(self) -> Path:
        return self.dir / "out" / "dsm" / "ambiguity.tif"

    def ok(self) -> "CarsRun":
        assert self.returncode == 0, f"cars run {self.name} failed ({self.returncode}):\n{self.log[-3000:]}"
        assert self.dsm.is_file(), f"cars run {self.name} wrote no DSM"
        return self


def read_dsm(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Heights (float64) and the valid pixels of a DSM."""
    import rasterio

    with rasterio.open(path) as ds:
        z = ds.read(1).astype(np.float64)
        nodata = ds.nodata
    valid = np.isfinite(z) if nodata is None else (z != nodata) & np.isfinite(z)
    return z, valid


def dsm_agreement(path: Path, reference: Path = REFERENCE_DSM) -> dict:
    """Median |Δz| (m) over the pixels valid in both DSMs, and the valid fractions (of the raster; of the
    reference's valid pixels)."""
    z, valid = read_dsm(path)
    z_ref, valid_ref = read_dsm(reference)
    if z.shape != z_ref.shape:
        raise AssertionError(f"{path.name} is {z.shape}, the reference {z_ref.shape}: not the same DSM grid")
    common = valid & valid_ref
    dz = np.abs(z[common] - z_ref[common])
    return {"median_abs_dz": float(np.median(dz)) if dz.size else float("inf"),
            "p90_abs_dz": float(np.percentile(dz, 90)) if dz.size else float("inf"),
            "valid_fraction": float(valid.mean()), "reference_valid_fraction": float(valid_ref.mean()),
            "common_of_reference": float(common.sum() / max(valid_ref.sum(), 1))}


# The agreement the rsadapt DSM must reach against CARS's own (Pandora) DSM of the pair: 1 px of disparity
# is 6.19 m here, so a few metres is a sub-pixel median disagreement; most of the reference must be covered.
MAX_MEDIAN_ABS_DZ = 4.0
MIN_COMMON_OF_REFERENCE = 0.9


def check_agreement(stats: dict) -> None:
    """Raise AssertionError unless ``stats`` (:func:`dsm_agreement`) agree with the reference DSM."""
    if not stats["median_abs_dz"] <= MAX_MEDIAN_ABS_DZ:
        raise AssertionError(f"median |dz| {stats['median_abs_dz']:.2f} m > {MAX_MEDIAN_ABS_DZ} m against CARS's DSM")
    if not stats["common_of_reference"] >= MIN_COMMON_OF_REFERENCE:
        raise AssertionError(f"only {stats['common_of_reference']:.1%} of the reference's valid pixels are valid here "
                             f"(< {MIN_COMMON_OF_REFERENCE:.0%})")


def error_lines(log: str) -> list[str]:
    """The ERROR lines of a CARS log."""
    return [line for line in log.splitlines() if " :: ERROR :: " in line]
