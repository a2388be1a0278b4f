"""The rsadapt CARS method on single epipolar tiles built as CARS builds them (xarray datasets, disparity grid
files read by CARS's own helpers): CARS's sign, the shift of the right tile, the validity bits, the margins
and the range refusal, bands. A pair with a known disparity makes every number checkable."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cars.core", reason="CARS is not installed in this venv: `make test-cars` runs these tests")

from tilekit import MODEL, H, W, grids, pair, texture, tile  # noqa: E402

from rsadapt_cars.matching import RangeRefused, network_bands, shift_columns, tile_shift  # noqa: E402
from rsadapt_cars.method import RsadaptMethod  # noqa: E402
from rsadapt_cars.options import OptionError  # noqa: E402


@pytest.fixture(scope="module")
def method():
    return RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "lr_check": False, "margin": 0})


def run(method, left, right, grid, *, left_mask=None, right_mask=None, disp_range, **kw):
    return method.run(tile(left, left_mask, disp_range=disp_range), tile(right, right_mask, disp_range=disp_range),
                      grid, compute_disparity_masks=True, **kw)


def interior(ds, d_cars: int) -> np.ndarray:
    """Columns whose match stays inside the tile with room for the network's border effects."""
    cols = np.arange(W)
    keep = (cols >= 16 + max(-d_cars, 0)) & (cols < W - 16 - max(d_cars, 0))
    return np.broadcast_to(keep[None], (H, W)) & (np.arange(H)[:, None] >= 8) & (np.arange(H)[:, None] < H - 8)


def check_disparity(ds, d_cars: int, tol: float = 0.5) -> float:
    """The median disparity of the valid interior pixels must be ``d_cars`` (CARS's sign) within ``tol``."""
    disp = ds["disp"].values
    valid = (ds["disp_msk"].values == 255) & interior(ds, d_cars)
    assert valid.mean() > 0.5, f"only {valid.mean():.1%} of the tile is valid"
    median = float(np.median(disp[valid]))
    assert abs(median - d_cars) <= tol, f"median disparity {median:.2f} px, expected {d_cars} (CARS sign)"
    return median


def test_cars_sign_on_a_known_disparity(method, tmp_path):
    left, right = pair(6)
    ds = run(method, left, right, grids(tmp_path, -20, 20), disp_range=(-20, 20))
    median = check_disparity(ds, 6)
    print(f"\nknown disparity +6 px (CARS sign): median {median:.3f} px")
    # the flipped convention (rsadapt's sign handed to CARS) is caught by the same check
    flipped_ds = ds.copy()
    flipped_ds["disp"] = -ds["disp"]
    with pytest.raises(AssertionError, match="expected 6"):
        check_disparity(flipped_ds, 6)


class _FlippedSign(RsadaptMethod, short_name=["rsadapt_test_flipped_tiles"]):
    names = ("rsadapt_test_flipped_tiles",)

    @staticmethod
    def to_cars(disparity):
        return disparity  # the bug: rsadapt's sign handed to CARS unchanged


def test_a_method_that_forgets_the_sign_flip_fails_the_check(tmp_path):
    flipped = _FlippedSign({"method": "rsadapt_test_flipped_tiles", "model": MODEL, "threads": 1, "lr_check": False,
                            "margin": 0})
    left, right = pair(6)
    ds = run(flipped, left, right, grids(tmp_path, -20, 20), disp_range=(-20, 20))
    with pytest.raises(AssertionError):
        check_disparity(ds, 6)


@pytest.mark.parametrize("d_cars, low, high", [(30, 20, 40), (70, 55, 85), (-60, -75, -45)])
def test_ranges_outside_the_network_are_reached_by_shifting_the_right_tile(method, tmp_path, d_cars, low, high):
    # 70 px and -60 px lie outside the network's [-48, 47] (either sign): only the shift brings them in
    left, right = pair(d_cars, seed=1)
    ds = run(method, left, right, grids(tmp_path, low, high), disp_range=(low, high))
    check_disparity(ds, d_cars)


def test_invalid_pixels_carry_carss_validity_bits(method, tmp_path):
    d = 6
    left, right = pair(d)
    left_mask = np.zeros((H, W), bool)
    left_mask[:, 60:70] = True  # left nodata
    right_mask = np.zeros((H, W), bool)
    right_mask[:, 120:130] = True  # right nodata: left columns 114..123 land there
    low = np.full((4, 9), -20.0)
    high = np.full((4, 9), 20.0)
    high[2:, :] = 3.0  # the lower half of the tile allows d <= 3 only: d = 6 is outside the grid there
    ds = run(method, left, right, grids(tmp_path, low, high), left_mask=left_mask, right_mask=right_mask,
             disp_range=(-20, 20))
    valid = ds["disp_msk"].values == 255
    disp = ds["disp"].values
    assert np.all(np.isnan(disp[~valid]))
    rows_ok = slice(8, 40)  # grid max 20 here (interpolated between grid rows 31.7 and 63.3 below)
    # left nodata: bit 0, invalid
    assert not valid[:, 60:70].any() and (ds["msk_invalid_ref"].values[:, 60:70] == 0).all()
    # matches on right nodata: bit 1
    assert not valid[rows_ok, 116:122].any()
    assert (ds["msk_invalid_sec"].values[rows_ok, 116:122] == 0).all()
    # outside the tile: the last d columns land beyond the right border: bit 1
    assert not valid[rows_ok, W - 3:].any() and (ds["msk_invalid_sec"].values[rows_ok, W - 3:] == 0).all()
    # outside the per-pixel grid: mismatch (bit 9), also in CARS's invalidity layer
    assert not valid[70:, 20:55].any() and (ds["msk_false_match"].values[70:, 20:55] == 0).all()
    mismatch = ds["invalidity_mask"].sel(invalidity_mask_type="mismatch").values
    assert mismatch[70:, 20:55].all() and not mismatch[rows_ok, 20:50].any()
    # elsewhere: valid, d = 6
    assert valid[rows_ok, 20:50].all() and np.abs(disp[rows_ok, 20:50] - d).max() < 1.0
    # the grid CARS keeps beside the disparity is the one matched against
    assert float(ds["disp_max_grid"].values[80, 30]) == pytest.approx(3.0)


def test_the_margins_are_cropped_off_as_carss_own_method_does(method, tmp_path):
    left, right = pair(6)
    m, keep = 40, 10
    grid = grids(tmp_path, -20, 20)
    ds = method.run(tile(left, disp_range=(-20, 20), margin=m), tile(right, disp_range=(-20, 20), margin=m), grid,
                    margins_to_keep=keep)
    # the region of interest plus the margin the point-cloud filters keep
    assert ds.sizes["col"] == W - 2 * m + 2 * keep and ds.sizes["row"] == H
    assert ds["col"].values[0] == m - keep and list(ds.attrs["margins"]) == [-keep, 0, keep, 0]
    whole = method.run(tile(left, disp_range=(-20, 20)), tile(right, disp_range=(-20, 20)), grid)
    np.testing.assert_array_equal(ds["disp"].values, whole["disp"].values[:, m - keep:W - m + keep])


def test_left_right_check_and_ambiguity_layer(tmp_path):
    lr = RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "lr_check": True, "margin": 0,
                        "generate_ambiguity": True})
    plain = RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "lr_check": False, "margin": 0})
    grid = grids(tmp_path, -20, 20)
    left, right = pair(6)
    ds = run(lr, left, right, grid, disp_range=(-20, 20))
    check_disparity(ds, 6)
    ambiguity = ds["ambiguity"].values
    assert np.nanmin(ambiguity) >= 0 and np.nanmax(ambiguity) <= 1
    inner = interior(ds, 6)
    assert np.nanmedian(ambiguity[inner]) < 0.3  # consistent views: confident
    # a right image of another place: the network still answers everywhere, the left-right check does not
    other = texture(H, W, seed=9)
    unchecked = run(plain, left, other, grid, disp_range=(-20, 20))
    checked = run(lr, left, other, grid, disp_range=(-20, 20))
    kept_plain = (unchecked["disp_msk"].values == 255)[inner].mean()
    kept_lr = (checked["disp_msk"].values == 255)[inner].mean()
    print(f"\nunrelated right image: valid {kept_plain:.1%} unchecked, {kept_lr:.1%} with lr_check")
    assert kept_plain > 0.8 and kept_lr < 0.5 * kept_plain
    assert np.nanmedian(checked["ambiguity"].values[inner]) > np.nanmedian(ambiguity[inner]) + 0.2


def test_margins_hold_the_reach_and_the_range_and_a_too_wide_range_is_refused(tmp_path):
    m = RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "margin": 12})
    grid_left = {"disp_to_alt_ratio": 6.19}
    fun = m.get_margins_fun(grid_left, grids(tmp_path, -10, 30).data, None, None)
    margins = fun(0, H, 0, W)
    left = margins["left_margin"].values.tolist()
    # CARS's order [left, up, right, down], the same for both images: the reach, plus the range's extent on
    # each side (left image: 12 + 30 left, 12 + 10 right; right image: 12 + 10 left, 12 + 30 right; the larger)
    assert left == [42, 12, 42, 12] and margins["right_margin"].values.tolist() == left
    assert (margins.attrs["disp_min"], margins.attrs["disp_max"]) == (-10, 30)
    # 200 px: wider than the network's 95, in CARS's main process (margins), before any tile is resampled
    wide = m.get_margins_fun(grid_left, grids(tmp_path, -100, 100).data, None, None)
    with pytest.raises(RangeRefused, match=r"\[-100, 100\] px \(CARS sign, 200 px wide\), wider than the 95 px"):
        wide(0, H, 0, W)
    # the elevation offsets of the dense-matching application narrow it, as for CARS's Pandora method
    narrowed = m.get_margins_fun(grid_left, grids(tmp_path, -100, 100).data, -61.9, 123.8)(0, H, 0, W)
    assert (narrowed.attrs["disp_min"], narrowed.attrs["disp_max"]) == (-10, 20)


def test_tile_shift_centres_the_range_and_refuses_a_wider_one():
    # CARS [20, 40] is rsadapt [-40, -20]; centred in [-48, 47]: s = 30 (network sees [-10, 10])
    assert tile_shift(20, 40, (-48, 48)) == 30
    assert tile_shift(-5, 5, (-48, 48)) in (0, -1)  # already centred (the network's centre is -0.5)
    assert tile_shift(-47, 48, (-48, 48)) == 0  # CARS [-47, 48] is rsadapt [-48, 47]: the network's own
    s = tile_shift(0, 95, (-48, 48))  # exactly as wide: must fit both ends
    assert -95 + s >= -48 and 0 + s <= 47
    with pytest.raises(RangeRefused, match="96 px wide"):
        tile_shift(0, 96, (-48, 48), model=MODEL)
    assert np.array_equal(shift_columns(np.arange(6)[None], 2), [[2, 3, 4, 5, 0, 0]])
    assert np.array_equal(shift_columns(np.arange(6)[None], -2), [[0, 0, 0, 1, 2, 3]])


def test_bands_replicate_a_panchromatic_band_or_read_three(tmp_path):
    pan = texture(4, 5)
    rgb = network_bands(pan[None], 3)
    assert rgb.shape == (4, 5, 3) and all(np.array_equal(rgb[..., c], pan) for c in range(3))
    # three CARS bands in the configured order for a 3-band network
    three = RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "margin": 0, "lr_check": False,
                           "bands": ["b2", "b1", "b0"]})
    assert three.used_config["required_bands"] == ["b0", "b2", "b1"]
    left, right = pair(6)
    bands_l = {"b0": left, "b1": left * 1.1, "b2": left * 0.9}
    bands_r = {"b0": right, "b1": right * 1.1, "b2": right * 0.9}
    ds = three.run(tile(left, disp_range=(-20, 20), bands=bands_l), tile(right, disp_range=(-20, 20), bands=bands_r),
                   grids(tmp_path, -20, 20))
    check_disparity(ds, 6)
    # a band the tile lacks: one line naming the key
    with pytest.raises(OptionError, match=r"dense_matching.bands=\['b2', 'b1', 'b0'\].*no band b2, b1"):
        three.run(tile(left, disp_range=(-20, 20)), tile(right, disp_range=(-20, 20)), grids(tmp_path, -20, 20))
    # ... and at CARS's input check (the loader), before any tile
    with pytest.raises(OptionError, match=r"the left image has no band b2, b1 \(its bands: b0\)"):
        three.loader.check_conf(three.corr_config, 0, 0, ["b0"], ["b0"])


def test_refit_builds_a_one_band_network(tmp_path):
    refit = RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "margin": 0, "lr_check": False,
                           "band_mode": "refit"})
    assert refit.model().in_chans == 1
    left, right = pair(6)
    ds = run(refit, left, right, grids(tmp_path, -20, 20), disp_range=(-20, 20))
    # a refit input conv is an approximation: the disparity must still be right to about a pixel
    check_disparity(ds, 6, tol=1.0)
