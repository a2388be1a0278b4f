"""Test-time steps on tiled prediction: valign finds each tile's own vertical offset, also on tiles the
scene statistics have z-scored already (the census then scales each image by its own range)."""
from pathlib import Path

import numpy as np
import pytest

import rsadapt
from rsadapt.classic import estimate_vertical_offset, to_gray_u8
from rsadapt.data.realtex import vertical_shift

US3D = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "us3d-jax"
needs_us3d = pytest.mark.skipif(not US3D.is_dir(), reason="../shared/data/us3d-jax (real US3D tiles) is not there")


def _tile(size=(256, 320)):
    ds = rsadapt.load_dataset(f"us3d:{US3D}")
    s = next(s for s in (ds[i] for i in range(len(ds))) if s["meta"]["id"] == "JAX_072_011_022")
    h, w = size
    left = s["left"].numpy().transpose(1, 2, 0)[:h, :w].astype(np.float32)
    right = s["right"].numpy().transpose(1, 2, 0)[:h, :w].astype(np.float32)
    return left, right, s["disp"][0].numpy()[:h, :w], int(s["meta"]["bit_depth"])


def test_gray_of_own_range_is_the_bit_depth_gray_for_a_full_range_image():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 2048, size=(64, 80, 3)).astype(np.float32)
    img[0, 0], img[0, 1] = 0, 2047
    by_depth = to_gray_u8(img, 11).astype(int)
    # z-scored, the bit depth says nothing; the image's own 0.5-99.5 % range gives the same ranks
    z = (img - img.mean()) / img.std()
    own = to_gray_u8(z, None).astype(int)
    assert own.min() == 0 and own.max() == 255
    assert np.corrcoef(own.ravel(), by_depth.ravel())[0, 1] > 0.99
    with np.errstate(all="ignore"):
        assert (to_gray_u8(z, 11) == 0).mean() > 0.4  # the bit-depth scale flattens z-scores: why None exists


@needs_us3d
def test_vertical_offset_of_z_scored_tiles_matches_the_raw_one():
    left, right, gt, bits = _tile()
    d = np.where(np.isfinite(gt), gt, 0).astype(np.float32)
    mean, std = left.mean(axis=(0, 1)), left.std(axis=(0, 1))
    found = {}
    for shift in (0.0, 1.5):
        r = vertical_shift(np.ascontiguousarray(right), shift) if shift else right
        raw = estimate_vertical_offset(left, r, d, bit_depth=bits)
        z = estimate_vertical_offset((left - mean) / std, (r - mean) / std, d, bit_depth=None)
        assert abs(z - raw) <= 0.25, (shift, raw, z)
        found[shift] = raw
    assert found[0.0] < -1.5  # this pair is off by about two rows of its own
    assert abs((found[1.5] - found[0.0]) - 1.5) <= 0.6


@needs_us3d
def test_tiled_predict_with_valign_undoes_the_pairs_vertical_offset_tile_by_tile():
    left, right, gt, bits = _tile()
    ok = np.isfinite(gt)

    def epe(d):
        return float(np.abs(d - gt)[ok & np.isfinite(d)].mean())

    d0 = np.where(ok, gt, 0).astype(np.float32)
    dy = estimate_vertical_offset(left, right, d0, bit_depth=bits)  # the offset the labels say
    kw = dict(tile=192, overlap=64, max_whole_pixels=100 * 100)  # 2x2 tiles, image normalisation by scene
    model = "pasmnet_lite.synth"  # trained without vertical offsets: sensitive to them
    plain = epe(rsadapt.predict(model, left, right, **kw))
    aligned = epe(rsadapt.predict(model, left, right, tta="valign", **kw))
    by_labels = epe(rsadapt.predict(model, left, vertical_shift(np.ascontiguousarray(right), -dy), **kw))
    assert aligned < plain - 0.2
    assert abs(aligned - by_labels) < 0.15  # label-free, per tile, as good as the labels' own offset


def test_predict_cli_rejects_an_unknown_tta_step(tmp_path, capsys):
    from rsadapt.cli.main import main

    img = tmp_path / "l.png"
    from rsadapt.io import write_png

    write_png(img, np.zeros((32, 32, 3), np.uint8))
    code = main(["predict", "--model", "hmsmnet_lite.us3d", "--left", str(img), "--right", str(img),
                 "--out", str(tmp_path / "d.tif"), "--tta", "valign,sharpen"])
    assert code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sharpen" in err[0]
    assert not (tmp_path / "d.tif").exists()


@needs_us3d
def test_predict_cli_tta_is_the_numpy_api_tta(tmp_path):
    from rsadapt.cli.main import main
    from rsadapt.io import read_image, write_tiff

    left, right, _, _ = _tile((200, 260))
    write_tiff(tmp_path / "l.tif", left.astype(np.uint16))
    write_tiff(tmp_path / "r.tif", right.astype(np.uint16))
    out = tmp_path / "d.tif"
    assert main(["predict", "--model", "pasmnet_lite.synth", "--left", str(tmp_path / "l.tif"), "--right",
                 str(tmp_path / "r.tif"), "--out", str(out), "--tile", "128", "--overlap", "32", "--tta", "valign",
                 "--quiet"]) == 0
    cli = read_image(out)[..., 0]
    cli = np.where(cli == -999, np.nan, cli)  # the GeoTIFF's nodata is the numpy API's NaN
    api = rsadapt.predict("pasmnet_lite.synth", left.astype(np.uint16), right.astype(np.uint16), tta="valign",
                          tile=128, overlap=32, max_whole_pixels=64 * 64)
    plain = rsadapt.predict("pasmnet_lite.synth", left.astype(np.uint16), right.astype(np.uint16),
                            tile=128, overlap=32, max_whole_pixels=64 * 64)
    assert np.array_equal(np.isnan(cli), np.isnan(api))
    assert np.nanmax(np.abs(cli - api)) < 1e-3
    assert np.nanmean(np.abs(cli - plain)) > 0.05  # the steps ran
