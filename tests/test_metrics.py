"""Signed metrics on hand-computed arrays, every nodata kind, aggregation, and the real US3D / Cones tiles."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch

from rsadapt.errors import RsadaptError
from rsadapt.metrics import METRIC_KEYS, MetricAccumulator, compute_metrics, format_metrics, valid_mask

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
US3D_DISP = SHARED / "us3d-jax" / "disp"
CONES = SHARED / "middlebury-cones"


def test_hand_computed_signed_metrics():
    # gt (nodata −999):      pred:               |err|:
    #   -4    0   2.5         -0.5  0.75  4.0      3.5  0.75  1.5
    #   10 -999   80          13.5  7.0   83.5     3.5   —    3.5
    # 5 valid pixels (0 is valid). EPE = 12.75/5 = 2.55. RMSE = sqrt((3·3.5² + 0.75² + 1.5²)/5) = sqrt(7.9125).
    # err > 3: gt −4, 10, 80 → d1_abs3 = 3/5. D1 also needs err > 5 %·|gt|: 0.2, 0.5 yes; 4.0 for gt 80 no → 2/5.
    # bad0.5 = 5/5, bad1 = 4/5 (all but 0.75), bad2 = 3/5, bad3 = 3/5.
    gt = np.array([[-4, 0, 2.5], [10, -999, 80]], dtype=np.float32)
    pred = np.array([[-0.5, 0.75, 4.0], [13.5, 7.0, 83.5]], dtype=np.float32)
    m = compute_metrics(pred, gt, nodata=-999)
    assert set(m) == set(METRIC_KEYS)
    assert m["n_pixels"] == 5
    assert m["epe"] == pytest.approx(2.55)
    assert m["rmse"] == pytest.approx(math.sqrt(7.9125))
    assert m["d1"] == pytest.approx(0.4)
    assert m["d1_abs3"] == pytest.approx(0.6)
    assert (m["bad0.5"], m["bad1"], m["bad2"], m["bad3"]) == pytest.approx((1.0, 0.8, 0.6, 0.6))
    assert m["pred_valid_frac"] == 1.0


# gt [[1, 2, S], [-3, S, 5]], pred [[2, 2, 100], [-1, 100, 5]]: 4 valid pixels, |err| = 1, 0, 2, 0
# → EPE 0.75, bad0.5 = 2/4, bad1 = 1/4 (only the 2), bad2 = 0.
@pytest.mark.parametrize("sentinel, nodata", [(-999.0, -999.0), (0.0, 0.0), (np.inf, np.inf), (np.inf, None),
                                              (np.nan, np.nan), (np.nan, None), (-np.inf, None)])
def test_each_nodata_kind(sentinel, nodata):
    gt = np.array([[1, 2, sentinel], [-3, sentinel, 5]], dtype=np.float32)
    pred = np.array([[2, 2, 100], [-1, 100, 5]], dtype=np.float32)
    m = compute_metrics(pred, gt, nodata=nodata)
    assert m["n_pixels"] == 4
    assert m["epe"] == pytest.approx(0.75)
    assert (m["bad0.5"], m["bad1"], m["bad2"]) == pytest.approx((0.5, 0.25, 0.0))


def test_undeclared_numeric_nodata_is_evaluated_and_zero_is_valid():
    gt = np.array([[1, 2, -999], [-3, 0, 5]], dtype=np.float32)
    pred = np.zeros_like(gt)
    assert compute_metrics(pred, gt)["n_pixels"] == 6  # −999 is only nodata when declared
    m = compute_metrics(pred, gt, nodata=-999)
    assert m["n_pixels"] == 5  # the 0 disparity counts
    assert m["epe"] == pytest.approx((1 + 2 + 3 + 0 + 5) / 5)


def test_non_finite_prediction_is_bad_but_not_in_epe():
    # pred NaN at gt 2, err 4 at gt 4: epe over the 3 finite = 4/3; bad3 = (nan + 4) / 4 pixels.
    gt = np.array([[1, 2], [3, 4]], dtype=np.float32)
    pred = np.array([[1, np.nan], [3, 8]], dtype=np.float32)
    m = compute_metrics(pred, gt)
    assert m["n_pixels"] == 4
    assert m["pred_valid_frac"] == pytest.approx(0.75)
    assert m["epe"] == pytest.approx(4 / 3)
    assert m["rmse"] == pytest.approx(math.sqrt(16 / 3))
    assert m["bad3"] == pytest.approx(0.5) and m["bad0.5"] == pytest.approx(0.5)
    assert m["d1"] == pytest.approx(0.5) and m["d1_abs3"] == pytest.approx(0.5)


def test_half_open_disp_range_and_valid_mask():
    gt = np.array([[-5, -1, 0, 3, 7]], dtype=np.float32)
    assert valid_mask(gt, disp_range=(-1, 3)).tolist() == [[False, True, True, False, False]]
    m = compute_metrics(np.zeros_like(gt), gt, disp_range=(-1, 3), valid=np.array([[1, 1, 0, 1, 1]]))
    assert m["n_pixels"] == 1 and m["epe"] == pytest.approx(1.0)
    with pytest.raises(RsadaptError, match=r"dmin < dmax"):
        valid_mask(gt, disp_range=(3, 3))


def test_empty_mask_gives_nan_not_a_crash():
    gt = np.full((3, 4), -999, np.float32)
    m = compute_metrics(np.zeros_like(gt), gt, nodata=-999)
    assert m["n_pixels"] == 0
    assert all(math.isnan(m[k]) for k in METRIC_KEYS if k != "n_pixels")
    assert "epe" in format_metrics(m) and "nan" in format_metrics(m)


def test_torch_any_leading_dims_matches_numpy():
    rng = np.random.default_rng(0)
    gt = rng.uniform(-20, 20, (2, 1, 8, 9)).astype(np.float32)
    gt[0, 0, 1, :3] = -999
    pred = gt + rng.normal(0, 2, gt.shape).astype(np.float32)
    ref = compute_metrics(pred, gt, nodata=-999)
    assert compute_metrics(torch.from_numpy(pred), torch.from_numpy(gt[:, 0]), nodata=-999) == ref
    assert ref["n_pixels"] == 2 * 8 * 9 - 3
    with pytest.raises(RsadaptError, match=r"shape mismatch: pred is \(2, 1, 8, 8\)"):
        compute_metrics(pred[..., :8], gt)


def test_accumulator_pixel_weighted_vs_image_mean():
    # A: |err| 0,0,0,4 over 4 px → epe 1.0, bad3 1/4.  B: |err| 1,0 over 2 px (third is nodata) → epe 0.5, bad3 0.
    # pixel-weighted: epe (4+1)/6, bad3 1/6.  image mean: epe (1.0+0.5)/2 = 0.75, bad3 (0.25+0)/2 = 0.125.
    acc = MetricAccumulator(nodata=-999)
    acc.update(np.array([1, 2, 3, 8.0]), np.array([1, 2, 3, 4.0]), image_id="A")
    acc.update(np.array([11, 20, 5.0]), np.array([10, 20, -999.0]), image_id="B")
    acc.update(np.zeros(3), np.full(3, -999.0), image_id="empty")  # no valid pixel: excluded from image_mean
    r = acc.result()
    assert r["n_images"] == 3 and r["n_images_evaluated"] == 2 and r["n_pixels"] == 6
    assert r["pixel"]["epe"] == pytest.approx(5 / 6)
    assert r["pixel"]["bad3"] == pytest.approx(1 / 6)
    assert r["pixel"]["n_pixels"] == 6
    assert r["image_mean"]["epe"] == pytest.approx(0.75)
    assert r["image_mean"]["bad3"] == pytest.approx(0.125)
    assert [p["id"] for p in r["per_image"]] == ["A", "B", "empty"]
    assert r["per_image"][1]["epe"] == pytest.approx(0.5) and r["per_image"][2]["n_pixels"] == 0


def test_accumulator_batch_and_merge_equal_single():
    rng = np.random.default_rng(1)
    gt = rng.uniform(-10, 10, (3, 1, 6, 7)).astype(np.float32)
    gt[1, 0, :4] = np.nan  # images with different valid counts
    pred = gt + rng.normal(0, 3, gt.shape).astype(np.float32)
    whole = MetricAccumulator()
    whole.update_batch(torch.from_numpy(pred), torch.from_numpy(gt), image_ids=["a", "b", "c"])
    part1, part2 = MetricAccumulator(), MetricAccumulator()
    part1.update(pred[0], gt[0], image_id="a")
    part2.update_batch(pred[1:], gt[1:], image_ids=["b", "c"])
    merged = part1.merge(part2).result()
    assert merged["pixel"] == pytest.approx(whole.result()["pixel"])
    assert merged["pixel"] == pytest.approx(compute_metrics(pred, gt))  # summed counts = one big image
    assert merged["image_mean"]["epe"] != pytest.approx(merged["pixel"]["epe"], abs=1e-6)


def _us3d_tiles():
    if not US3D_DISP.is_dir():
        pytest.skip(f"shared US3D tiles not found at {US3D_DISP}")
    return sorted(US3D_DISP.glob("*_LEFT_DSP.tif"))


def test_zero_prediction_on_real_us3d_tiles():
    from rsadapt.io import read_disparity

    acc = MetricAccumulator()
    total_abs, total_n = 0.0, 0
    for path in _us3d_tiles():
        raw = tifffile.imread(path).astype(np.float64)  # independent of rsadapt.io
        keep = raw != -999
        expected = np.abs(raw[keep]).mean()
        gt = read_disparity(path, nodata=-999)
        m = acc.update(np.zeros_like(gt), gt, image_id=path.name)
        assert m["n_pixels"] == keep.sum()
        assert m["epe"] == pytest.approx(expected, rel=1e-9)
        assert (gt[keep] < 0).any()  # negatives are evaluated, not masked
        total_abs += np.abs(raw[keep]).sum()
        total_n += keep.sum()
        if path.name.startswith("JAX_072_011_022"):
            assert m["epe"] == pytest.approx(2.34, abs=0.01)
    assert acc.result()["pixel"]["epe"] == pytest.approx(total_abs / total_n, rel=1e-9)


def test_zero_prediction_on_cones_nodata_zero():
    path = CONES / "Cones_LEFT_GT.tif"
    if not path.is_file():
        pytest.skip(f"shared Cones data not found at {path}")
    gt = tifffile.imread(path)
    m = compute_metrics(np.zeros_like(gt), gt, nodata=0)
    assert m["epe"] == pytest.approx(gt[gt != 0].astype(np.float64).mean(), rel=1e-9)
    assert m["n_pixels"] == np.count_nonzero(gt)
