"""The whole CARS pipeline (``cars CONF``: subsampling, tie points, epipolar resampling, dense matching,
triangulation, rasterisation) on the shared Gizeh Pléiades pair with an rsadapt zoo model as its
dense-matching method, against the DSM CARS 1.3.0 makes there with its own method (Pandora census + SGM).

The CARS runs are subprocesses started together when the first test needs one (they overlap on the cores),
each test waits for its own:

- ``mp``: CARS's multiprocessing orchestrator, 2 workers, 400-px epipolar tiles (3 tiles, with margins), the
  ambiguity layer asked for (``output.auxiliary.ambiguity``: 1 − rsadapt's confidence);
- ``dask``: the same configuration on CARS's local Dask cluster: the same DSM and ambiguity, bit for bit;
- ``flipped``: the rsadapt method with its sign conversion forgotten (flipped_sign_cars.py): the DSM check fails;
- ``wide``: no tie points, so CARS's elevation bounds give a 1600-px range: refused, one line in CARS's log;
- ``bad_tag``: an unknown zoo tag: one line in CARS's log, before any work.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("cars.core", reason="CARS is not installed in this venv: `make test-cars` runs these tests")

from carskit import (HERE, MAX_MEDIAN_ABS_DZ, REFERENCE_DSM, CarsRun, check_agreement,  # noqa: E402
                     dsm_agreement, error_lines, gizeh_config, read_dsm, require_gizeh)

MODEL = "hmsmnet_lite.us3d"
DENSE = {"method": "rsadapt", "model": MODEL, "tile_size": 400}
AUXILIARY = {"ambiguity": True}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    require_gizeh()
    work = tmp_path_factory.mktemp("cars-gizeh")
    started = {}

    def start(name, conf, runner=None):
        started[name] = CarsRun(name, conf, work, runner)

    start("bad_tag", gizeh_config(work, dense_matching={**DENSE, "model": "hmsmnet_lite.nope"}))
    start("mp", gizeh_config(work, dense_matching=DENSE, orchestrator={"mode": "multiprocessing", "nb_workers": 2},
                             auxiliary=AUXILIARY))
    # CARS 1.3.0's Dask cluster writes its configuration into a folder it has not made yet: make it
    (work / "dask" / "out" / "intermediate_data" / "subsampling").mkdir(parents=True)
    start("dask", gizeh_config(work, dense_matching=DENSE, orchestrator={"mode": "local_dask", "nb_workers": 2},
                               auxiliary=AUXILIARY))
    start("flipped", gizeh_config(work, dense_matching={**DENSE, "method": "rsadapt_flipped_sign"},
                                  orchestrator={"mode": "sequential"}),
          runner=[sys.executable, str(HERE / "flipped_sign_cars.py")])
    start("wide", gizeh_config(work, dense_matching=DENSE, narrow=False, pipeline=["surface_modeling", "formatting"]))
    yield started
    for run in started.values():
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.wait()


def test_cars_with_an_rsadapt_model_makes_a_dsm_that_agrees_with_carss_own(runs):
    run = runs["mp"].ok()
    stats = dsm_agreement(run.dsm)
    print(f"\nrsadapt {MODEL} in CARS (multiprocessing, 2 workers): {run.seconds:.0f} s; median |dz| "
          f"{stats['median_abs_dz']:.2f} m (p90 {stats['p90_abs_dz']:.2f} m) against CARS's Pandora DSM on the common "
          f"valid pixels; valid {stats['valid_fraction']:.1%} of the DSM "
          f"(reference {stats['reference_valid_fraction']:.1%}), "
          f"{stats['common_of_reference']:.1%} of the reference's valid pixels")
    check_agreement(stats)
    z, valid = read_dsm(run.dsm)
    # Gizeh: the plateau and the pyramids, 6-210 m in CARS's reference
    assert 0 < np.percentile(z[valid], 5) and np.percentile(z[valid], 99) < 250
    log = run.log
    assert "rsadapt: epipolar tiles of 400 px" in log and not error_lines(log)
    workers = (run.dir / "out" / "logs").rglob("workers.log")
    loads = {line.split(" :: ")[0] for path in workers for line in path.read_text().splitlines()
             if "rsadapt: loaded" in line}
    assert 1 <= len(loads) <= 2  # once per worker process that ran a tile (2 workers)


def test_the_ambiguity_layer_is_one_minus_rsadapts_confidence_and_it_is_informative(runs):
    run = runs["mp"].ok()
    import rasterio

    with rasterio.open(run.ambiguity) as ds:
        ambiguity = ds.read(1).astype(np.float64)
        nodata = ds.nodata
    z, valid = read_dsm(run.dsm)
    z_ref, valid_ref = read_dsm(REFERENCE_DSM)
    has = valid & valid_ref & np.isfinite(ambiguity) & (ambiguity != nodata)
    assert has.sum() > 0.9 * (valid & valid_ref).sum()
    amb = ambiguity[has]
    assert amb.min() >= 0 and amb.max() <= 1
    dz = np.abs(z - z_ref)[has]
    low, high = np.median(dz[amb <= np.median(amb)]), np.median(dz[amb > np.median(amb)])
    print(f"\nambiguity median {np.median(amb):.3f}: median |dz| {low:.2f} m on the less ambiguous half, "
          f"{high:.2f} m on the more ambiguous half")
    assert low < high  # the confident half agrees better with CARS's own DSM


def test_both_orchestrator_modes_give_the_same_dsm(runs):
    mp, dask = runs["mp"].ok(), runs["dask"].ok()
    z_mp, valid_mp = read_dsm(mp.dsm)
    z_dask, valid_dask = read_dsm(dask.dsm)
    print(f"\nmultiprocessing {mp.seconds:.0f} s, local Dask {dask.seconds:.0f} s: "
          f"{np.count_nonzero(valid_mp)} valid pixels each")
    np.testing.assert_array_equal(valid_mp, valid_dask)
    np.testing.assert_array_equal(z_mp[valid_mp], z_dask[valid_dask])
    import rasterio

    with rasterio.open(mp.ambiguity) as a, rasterio.open(dask.ambiguity) as b:
        amb_a, amb_b = a.read(1), b.read(1)
        # pixels without a value: the orchestrators fill them differently (NaN or the layer's nodata, 255),
        # the same "no value"; where there is one it must be the same
        none_a = ~np.isfinite(amb_a) | (amb_a == a.nodata)
        none_b = ~np.isfinite(amb_b) | (amb_b == b.nodata)
        np.testing.assert_array_equal(none_a, none_b)
        np.testing.assert_array_equal(amb_a[~none_a], amb_b[~none_b])
        assert (~none_a).sum() > 0.5 * valid_mp.sum()


def test_a_flipped_sign_is_caught_by_the_dsm_check(runs):
    run = runs["flipped"].ok()
    stats = dsm_agreement(run.dsm)
    print(f"\nflipped sign: median |dz| {stats['median_abs_dz']:.2f} m, {stats['common_of_reference']:.1%} of the "
          f"reference's valid pixels")
    with pytest.raises(AssertionError):
        check_agreement(stats)
    assert stats["median_abs_dz"] > 3 * MAX_MEDIAN_ABS_DZ or stats["common_of_reference"] < 0.5


def test_a_range_wider_than_the_models_is_one_clear_error_in_carss_log(runs):
    run = runs["wide"]
    assert run.returncode != 0
    errors = error_lines(run.log)
    print(f"\n{errors[0] if errors else run.log[-1500:]}")
    assert len(errors) == 1
    assert ("dense_matching (method rsadapt, model='hmsmnet_lite.us3d'): the disparity range of epipolar rows"
            in errors[0])
    assert "wider than the 95 px that hmsmnet_lite.us3d searches ([-48, 47] in rsadapt's sign" in errors[0]
    assert "lower_margin / upper_margin" in errors[0]
    assert not run.dsm.exists()


def test_a_bad_model_tag_is_one_clear_error_in_carss_log(runs):
    run = runs["bad_tag"]
    assert run.returncode != 0
    errors = error_lines(run.log)
    assert len(errors) == 1, errors
    assert "dense_matching.model='hmsmnet_lite.nope' (method rsadapt): unknown zoo tag 'hmsmnet_lite.nope'" in errors[0]
    assert "hmsmnet_lite.us3d" in errors[0]  # the tags that do exist for that architecture
    assert "Check configuration" in run.log and "Started task" not in run.log  # refused before any work
