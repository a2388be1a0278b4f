"""Confidence map and validity bitmask of the left-right check (issue 13): constructed geometry with a
known occluded strip, a mismatch, nodata and out-of-range pixels; a trained zoo model on a pair shifted by
a known amount; the networks' own confidences; the CLI outputs."""
from __future__ import annotations

import numpy as np
import pytest
import tifffile
import torch

import rsadapt
from rsadapt.cli.main import main
from rsadapt.io import write_tiff
from rsadapt.predict.confidence import LR_INCONSISTENT, NODATA, OCCLUDED, OUT_OF_RANGE, lr_products
from rsadapt.predict.tiling import network_confidence
from rsadapt.types import StereoOutput

H, W = 8, 64


def _foreground_scene():
    """Background at d = 2, a foreground block at left columns [30, 40) with d = 8. In the right image the
    block sits at [22, 32) and hides the background the left image shows at [24, 30)."""
    d_left = np.full((H, W), 2.0, np.float32)
    d_left[:, 30:40] = 8.0
    d_right = np.full((H, W), 2.0, np.float32)
    d_right[:, 22:32] = 8.0
    return d_left, d_right


def test_an_occluded_strip_beside_a_foreground_and_the_image_border():
    d_left, d_right = _foreground_scene()
    ones = np.ones((H, W), bool)
    validity, conf = lr_products(d_left, d_right, ones, ones, disp_range=(-16, 16))
    expected = np.zeros((H, W), np.uint8)
    expected[:, 24:30] = OCCLUDED  # hidden behind the foreground in the right view
    expected[:, :2] = OCCLUDED  # their match x - 2 falls outside the right image
    np.testing.assert_array_equal(validity, expected)
    assert (conf[validity == 0] == 1.0).all() and (conf[validity != 0] == 0.0).all()


def test_mismatch_nodata_and_out_of_range_bits():
    d_left, d_right = _foreground_scene()
    left_valid = np.ones((H, W), bool)
    right_valid = np.ones((H, W), bool)
    d_left[3, 50] = 5.0  # matches right column 45 (d_r = 2): visible there, but the views disagree
    d_left[4, 55] = 2.5  # a small sub-pixel error: still consistent, lower confidence
    left_valid[0, 10:14] = False  # no data in the left image
    right_valid[6, 48] = False  # left pixel (6, 50) lands on a right nodata pixel
    d_left[7, 45] = 50.0  # beyond the searched range: its match 45 - 50 is outside the right image
    validity, conf = lr_products(d_left, d_right, left_valid, right_valid, disp_range=(-16, 16))
    assert validity[3, 50] == LR_INCONSISTENT and conf[3, 50] == pytest.approx(1 / (1 + 3))
    assert validity[4, 55] == 0 and 0.5 < conf[4, 55] < 1.0
    assert (validity[0, 10:14] == NODATA).all() and np.isnan(conf[0, 10:14]).all()
    assert validity[6, 50] & NODATA
    assert validity[7, 45] & OUT_OF_RANGE and validity[7, 45] & OCCLUDED  # its match is outside the image
    assert validity[7, 44] == 0 and validity[7, 46] == 0
    # the network's own confidence scales the left-right one
    net = np.full((H, W), 0.5, np.float32)
    _, scaled = lr_products(d_left, d_right, left_valid, right_valid, network_confidence=net)
    np.testing.assert_allclose(scaled[validity == 0], conf[validity == 0] * 0.5)


def _shifted_pair(h, w, shift, seed=0, blur=1.5):
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w + 16, 3)).astype(np.float32), (0, 0), blur)
    base = ((base - base.min()) / (base.max() - base.min()) * 220 + 20).astype(np.uint8)
    return base[:, 8:8 + w].copy(), base[:, 8 + shift:8 + shift + w].copy()


def test_a_trained_model_on_a_known_shift_flags_its_wrong_pixels_the_border_strip_and_nodata():
    shift = 4  # left x is at x - 4 in the right: the first 4 left columns are not in the right image
    left, right = _shifted_pair(96, 160, shift, blur=2.5)
    left[40:50, 60:80] = 0  # a nodata patch
    res = rsadapt.predict("pasmnet_lite.synth", left, right, confidence=True)
    assert isinstance(res, rsadapt.predict.Prediction)
    d, conf, validity = res
    assert d.shape == conf.shape == validity.shape == (96, 160) and validity.dtype == np.uint8
    hole = np.zeros((96, 160), bool)
    hole[40:50, 60:80] = True
    assert (validity[hole] == NODATA).all() and np.isnan(conf[hole]).all() and np.isnan(d[hole]).all()
    inner = np.zeros((96, 160), bool)
    inner[:, 12:-12] = True
    inner &= ~hole
    error = np.abs(d - shift)
    ok, bad = inner & (validity == 0), inner & (validity != 0)
    assert ok.sum() > 0.85 * inner.sum()  # consistent where both views see the texture
    assert error[ok].mean() < 0.5 and error[ok].mean() < 0.5 * error[bad].mean()  # the flags pick the wrong pixels
    assert conf[ok].mean() > 2 * conf[:, :shift - 1].mean()  # the strip the right view never saw
    assert np.all(validity[:, :shift - 1] != 0, axis=1).mean() > 0.3


@pytest.mark.parametrize("tag,key", [("cfnet_lite.synth", "uncertainty"), ("pasmnet_lite.synth", "confidence")])
def test_networks_own_confidence_is_read_from_their_eval_extras(tag, key):
    model = rsadapt.create_model(tag, pretrained=True).eval()
    left, right = _shifted_pair(64, 96, 3)
    lt = torch.from_numpy(left.transpose(2, 0, 1).astype(np.float32))[None]
    rt = torch.from_numpy(right.transpose(2, 0, 1).astype(np.float32))[None]
    with torch.inference_mode():
        out = model(lt, rt)
    assert key in out.extras
    conf = network_confidence(out, 64, 96)
    assert conf is not None and conf.shape == (64, 96) and conf.min() >= 0.0 and conf.max() <= 1.0
    assert conf.std() > 0  # a map, not a constant
    raw = out.extras[key][0, 0].numpy()
    expected = 1.0 / (1.0 + raw) if key == "uncertainty" else raw
    np.testing.assert_allclose(conf, np.clip(expected[:, -96:], 0, 1), rtol=1e-6)


def test_network_confidence_wider_than_the_output_is_cropped_on_the_left():
    sigma = torch.arange(12, dtype=torch.float32).view(1, 1, 1, 12).expand(1, 1, 2, 12)
    out = StereoOutput(disparity=torch.zeros(1, 1, 2, 8), extras={"uncertainty": sigma})
    np.testing.assert_allclose(network_confidence(out, 2, 8)[0], 1.0 / (1.0 + np.arange(4, 12)))
    assert network_confidence(StereoOutput(disparity=torch.zeros(1, 1, 2, 8)), 2, 8) is None


def test_cli_writes_confidence_and_validity_geotiffs(tmp_path, capsys):
    left, right = _shifted_pair(80, 120, 3, blur=2.5)
    left[:10, :20] = 0
    write_tiff(tmp_path / "L.tif", left)
    write_tiff(tmp_path / "R.tif", right)
    rc = main(["predict", "--model", "pasmnet_lite.synth", "--left", str(tmp_path / "L.tif"), "--right",
               str(tmp_path / "R.tif"), "--out", str(tmp_path / "D.tif"), "--confidence", str(tmp_path / "C.tif"),
               "--validity", str(tmp_path / "V.tif"), "--tile", "64", "--overlap", "32", "--quiet"])
    assert rc == 0
    validity = tifffile.imread(tmp_path / "V.tif")
    conf = tifffile.imread(tmp_path / "C.tif")
    assert validity.dtype == np.uint8 and conf.dtype == np.float32
    assert (validity[:10, :20] == NODATA).all() and (conf[:10, :20] == -999.0).all()
    ok = conf[validity == 0]
    assert ok.size > 0.7 * validity.size and ok.min() > 0 and ok.max() <= 1.0
    rc = main(["predict", "--model", "pasmnet_lite.synth", "--left", str(tmp_path / "L.tif"), "--right",
               str(tmp_path / "R.tif"), "--out", str(tmp_path / "D2.tif"), "--validity", "--quiet"])
    assert rc == 2 and "--validity needs an output path" in capsys.readouterr().err
