"""``predict``'s bad inputs of issue 24 in the style of the bad-input table (tests/test_bad_inputs.py): each
case exits 2 with exactly one ``rsadapt: error:`` line naming the file / value, no traceback, and leaves
every file of the workspace byte-identical (no temp file left). Then what the fixes keep working: the
georeference of JPEG2000 / VRT inputs, a range as wide as the image, the default overlap measured on the
model, ``--overlap 0`` on one tile, ``--quiet``, the free-disk warning, and ``rsadapt.predict`` on a right
view without data (item 6, the numpy API)."""
from __future__ import annotations

import json
import shutil
import warnings
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch

import rsadapt
from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.io import read_disparity, write_disparity_tiff, write_tiff
from test_bad_inputs import _snapshot  # the workspace snapshot the table compares

P = ["predict", "--model", "hmsmnet_lite.synth", "--quiet"]
TINY = ["--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image"]
UTM31 = "EPSG:32631"


def _textured(h, w, shift=2, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w + 16, 3)).astype(np.float32), (0, 0), 1.5)
    base = ((base - base.min()) / (base.max() - base.min()) * 220 + 20).astype(np.uint8)
    return base[:, 8:8 + w].copy(), base[:, 8 + shift:8 + shift + w].copy()


def _geotiff(path: Path, image: np.ndarray, crs: str | None, rpcs: bool = False) -> None:
    """A GeoTIFF written by GDAL: CRS and transform (north-up, 0.5 m), or RPCs only."""
    import rasterio
    from affine import Affine
    from rasterio.rpc import RPC

    h, w, c = image.shape
    profile = dict(driver="GTiff", width=w, height=h, count=c, dtype=str(image.dtype))
    if crs:
        profile.update(crs=crs, transform=Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 3300000.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)  # RPCs only: no transform
        ds = rasterio.open(path, "w", **profile)
    with ds:
        ds.write(np.moveaxis(image, 2, 0))
        if rpcs:
            ds.rpcs = RPC(height_off=30.0, height_scale=500.0, lat_off=30.1, lat_scale=0.1,
                          line_den_coeff=[1.0] + [0.0] * 19, line_num_coeff=[0.0, 0.0, -1.0] + [0.0] * 17, line_off=h / 2, line_scale=h / 2,
                          long_off=-81.6, long_scale=0.1, samp_den_coeff=[1.0] + [0.0] * 19,
                          samp_num_coeff=[0.0, 1.0] + [0.0] * 18, samp_off=w / 2, samp_scale=w / 2)


def _zero_scene(path: Path, size: int = 8192) -> None:
    """A ~100 KB deflate TIFF declaring a size² scene of zeros (the header check accepts it: the data could
    hold it), a small cousin of the 40000² one of issue 24."""
    tile = np.zeros((256, 256), np.uint8)
    tifffile.imwrite(path, (tile for _ in range((size // 256) ** 2)), shape=(size, size), dtype=np.uint8,
                     tile=(256, 256), compression="zlib", photometric="minisblack")


def _build(w: Path) -> None:
    left, right = _textured(64, 96)
    write_tiff(w / "L.tif", left)
    write_tiff(w / "R.tif", right)
    left, right = _textured(64, 128, seed=1)
    write_tiff(w / "L128.tif", left)
    write_tiff(w / "R128.tif", right)
    left, right = _textured(40, 48, seed=2)
    write_tiff(w / "N48_L.tif", left)
    write_tiff(w / "N48_R.tif", right)
    (w / "mixed.txt").write_text("L128.tif R128.tif\nN48_L.tif N48_R.tif\n")
    left, right = _textured(64, 96, seed=3)
    _geotiff(w / "L_utm31.tif", left, UTM31)
    _geotiff(w / "R_utm32.tif", right, "EPSG:32632")
    _zero_scene(w / "zeros.tif")
    write_disparity_tiff(w / "old.tif", np.full((64, 96), 1.5, np.float32))  # must survive every failure


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    w = tmp_path_factory.mktemp("bad_predict")
    _build(w)
    return w


def _free(monkeypatch, free: int) -> None:
    """Pretend the disk holding the outputs has ``free`` bytes free."""
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10 * free + 1, 9 * free + 1, free))


MIB = 2 ** 20
# (id, argv with {w} for the workspace, fragments the error line must contain, extra environment; "__free__":
# the free disk the case runs with)
CASES = [
    # -- item 8: a range wider than the image (the memory limit makes the old code fail fast, and differently)
    ("range-far-wider-than-image", ["predict", *TINY[:2], "--disp-range", "-100000", "100000", "--normalization",
                                    "image", "--left", "{w}/L128.tif", "--right", "{w}/R128.tif", "--out",
                                    "{w}/old.tif", "--quiet"],
     ("--disp-range -100000 100000 is wider than the scene", "L128.tif", "128 px"), {"RSADAPT_MEMORY_LIMIT": "256M"}),
    ("range-one-end-beyond-width", ["predict", *TINY[:2], "--disp-range", "0", "200", "--normalization", "image",
                                    "--left", "{w}/L128.tif", "--right", "{w}/R128.tif", "--out", "{w}/o.tif"],
     ("--disp-range 0 200", "128 px", "[0, 128]"), {}),
    ("range-negative-end-beyond-width", ["predict", *TINY[:2], "--disp-range", "-129", "16", "--normalization",
                                         "image", "--left", "{w}/L128.tif", "--right", "{w}/R128.tif", "--out",
                                         "{w}/o.tif"],
     ("--disp-range -129 16", "128 px"), {}),
    ("range-wider-than-a-batch-scene", ["predict", *TINY[:2], "--disp-range", "-64", "64", "--normalization", "image",
                                        "--batch", "{w}/mixed.txt", "--out-dir", "{w}/batch_out", "--quiet"],
     ("--disp-range -64 64", "N48_L.tif", "48 px"), {}),
    ("range-wider-than-scene-out-dir", ["predict", *TINY[:2], "--disp-range", "-97", "8", "--normalization", "image",
                                        "--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out-dir", "{w}/od"],
     ("-97 8", "96 px"), {}),
    # -- item 9: --overlap 0 is for one tile only
    ("overlap-0-on-several-tiles", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/old.tif",
                                        "--tile", "64", "--overlap", "0"],
     ("--overlap 0 needs one tile to cover the scene", "L.tif is 64x96", "--tile 64"), {}),
    ("overlap-0-on-several-tiles-batch", P + ["--batch", "{w}/mixed.txt", "--out-dir", "{w}/batch_out", "--tile",
                                              "64", "--overlap", "0"],
     ("--overlap 0 needs one tile", "L128.tif is 64x128"), {}),
    # -- item 7: views in two CRSs
    ("crs-mismatch", P + ["--left", "{w}/L_utm31.tif", "--right", "{w}/R_utm32.tif", "--out", "{w}/old.tif"],
     ("L_utm31.tif is in EPSG:32631", "R_utm32.tif is in EPSG:32632"), {}),
    ("crs-mismatch-out-dir", P + ["--left", "{w}/L_utm31.tif", "--right", "{w}/R_utm32.tif", "--out-dir", "{w}/od"],
     ("EPSG:32631", "EPSG:32632"), {}),
    # -- item 14: the scene's buffers against the free disk, before any work
    ("disk-too-small-for-buffers", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/old.tif"],
     ("not enough disk space in", "prediction buffers of the 64x96 scene", "L.tif"), {"__free__": 40_000}),
    ("disk-declared-huge-zero-scene", ["predict", *TINY, "--left", "{w}/zeros.tif", "--right", "{w}/zeros.tif",
                                       "--out", "{w}/o.tif", "--quiet"],
     ("8192x8192 scene", "zeros.tif", "(2 float32 maps)", "0.50 GiB needed", "64.0 MiB free"), {"__free__": 64 * MIB}),
    ("disk-buffers-of-every-view", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/old.tif",
                                        "--validity", "{w}/v.tif"],
     ("(4 float32 maps)",), {"__free__": 64 * 96 * 4 * 3}),
    ("disk-too-small-for-band-files", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out-dir", "{w}/od"],
     ("not enough disk space", "band files of the 64x96 scene"), {"__free__": 10_000}),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, workspace, capsys, monkeypatch):
    name, argv, fragments, env = case
    env = dict(env)
    free = env.pop("__free__", None)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    if free is not None:
        _free(monkeypatch, free)
    argv = [a.replace("{w}", str(workspace)) for a in argv]
    before = _snapshot(workspace)
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, (name, rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rsadapt: error:"), (name, err)
    assert "Traceback" not in err and all(f in lines[0] for f in fragments), (name, err)
    after = _snapshot(workspace)
    assert after == before, (name, sorted(set(after) ^ set(before)))


# -- item 7: JPEG2000 and VRT inputs keep their georeference ------------------------------------------------
@pytest.fixture(scope="module")
def geo_pairs(tmp_path_factory):
    import rasterio.shutil

    w = tmp_path_factory.mktemp("geo")
    left, right = _textured(64, 96, seed=4)
    _geotiff(w / "L.tif", left, UTM31)
    _geotiff(w / "R.tif", right, UTM31)
    for name in ("L", "R"):
        rasterio.shutil.copy(w / f"{name}.tif", w / f"{name}.jp2", driver="JP2OpenJPEG", QUALITY=100, REVERSIBLE="YES")
        rasterio.shutil.copy(w / f"{name}.tif", w / f"{name}.vrt", driver="VRT")
    _geotiff(w / "L_rpc.tif", left, None, rpcs=True)
    _geotiff(w / "R_rpc.tif", right, None, rpcs=True)
    return w


@pytest.mark.parametrize("suffix", [".jp2", ".vrt", ".tif"])
def test_gdal_format_inputs_keep_crs_and_transform(geo_pairs, tmp_path, suffix):
    import rasterio

    w = geo_pairs
    rc = main(["predict", *TINY, "--left", str(w / f"L{suffix}"), "--right", str(w / f"R{suffix}"), "--out",
               str(tmp_path / "d.tif"), "--right-out", str(tmp_path / "dr.tif"), "--quiet"])
    assert rc == 0
    with rasterio.open(w / "L.tif") as src:
        want = src.transform
    for out in ("d.tif", "dr.tif"):
        with rasterio.open(tmp_path / out) as ds:
            assert ds.crs == rasterio.crs.CRS.from_string(UTM31), (suffix, out, ds.crs)
            assert ds.transform.almost_equals(want) and ds.transform.c == 500000.0 and ds.transform.a == 0.5
            assert ds.nodata == -999.0


def test_geotiff_rpcs_still_reach_the_output_and_a_view_without_crs_is_no_mismatch(geo_pairs, tmp_path):
    import rasterio

    w = geo_pairs
    assert main(["predict", *TINY, "--left", str(w / "L_rpc.tif"), "--right", str(w / "R.tif"), "--out",
                 str(tmp_path / "d.tif"), "--quiet"]) == 0  # RPCs only on the left: nothing to compare
    with rasterio.open(tmp_path / "d.tif") as ds, rasterio.open(w / "L_rpc.tif") as src:
        assert ds.rpcs is not None and ds.rpcs.to_dict() == src.rpcs.to_dict() and ds.crs is None


# -- item 8: a range as wide as the image is accepted ------------------------------------------------------
def test_a_range_as_wide_as_the_image_runs(tmp_path):
    left, right = _textured(32, 48, seed=5)
    write_tiff(tmp_path / "L.tif", left)
    write_tiff(tmp_path / "R.tif", right)
    for dmin, dmax in ((-48, 48), (0, 48)):
        out = tmp_path / f"d{dmin}.tif"
        assert main(["predict", "--model", "hmsmnet_tiny", "--disp-range", str(dmin), str(dmax), "--normalization",
                     "image", "--left", str(tmp_path / "L.tif"), "--right", str(tmp_path / "R.tif"), "--out", str(out),
                     "--quiet"]) == 0
        assert read_disparity(out).shape == (32, 48)


def test_range_check_is_one_line_naming_range_and_width():
    from rsadapt.predict import check_range_width

    check_range_width((-128, 128), 128)
    check_range_width((-5, 128), 128)
    for rng, bad in (((-129, 0), "-129 0"), ((0, 129), "0 129"), ((-100000, 100000), "-100000 100000")):
        with pytest.raises(RsadaptError, match="is wider than the image, 128 px wide") as info:
            check_range_width(rng, 128)
        assert bad in str(info.value) and "\n" not in str(info.value)


# -- item 9: the default overlap is measured on the model; 0 on one tile; --quiet --------------------------
@pytest.fixture(scope="module")
def lite_pair(tmp_path_factory):
    w = tmp_path_factory.mktemp("lite")
    left, right = _textured(128, 512, shift=3, seed=6)
    write_tiff(w / "L.tif", left)
    write_tiff(w / "R.tif", right)
    model = rsadapt.create_model("hmsmnet_lite.synth", pretrained=True).eval()
    lt = torch.from_numpy(left.transpose(2, 0, 1).astype(np.float32))[None]
    rt = torch.from_numpy(right.transpose(2, 0, 1).astype(np.float32))[None]
    with torch.inference_mode():
        whole = model(lt, rt).disparity[0, 0].numpy()
    return w, model, whole


def _run(w, out, *extra):
    return main(["predict", "--model", "hmsmnet_lite.synth", "--left", str(w / "L.tif"), "--right", str(w / "R.tif"),
                 "--out", str(out), *extra])


def test_default_overlap_is_measured_on_the_model(lite_pair, tmp_path, capsys):
    from rsadapt.predict import auto_overlap

    w, model, _ = lite_pair
    assert _run(w, tmp_path / "default.tif", "--tile", "128") == 0  # the old default (128) was refused here
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["overlap"] == auto_overlap(model, 128, warn=False) == 64 and summary["tiles"] == 7
    assert err.count("\n") == 1 and "warning: the tile border moves this model's output" in err  # a global op
    assert _run(w, tmp_path / "auto.tif", "--tile", "128", "--overlap", "auto", "--quiet") == 0
    assert (tmp_path / "auto.tif").read_bytes() == (tmp_path / "default.tif").read_bytes()


def test_default_overlap_brings_the_tiles_closer_to_the_whole_image(lite_pair, tmp_path, capsys):
    w, _, whole = lite_pair
    assert _run(w, tmp_path / "default.tif", "--tile", "256", "--quiet") == 0
    assert _run(w, tmp_path / "small.tif", "--tile", "256", "--overlap", "16", "--quiet") == 0
    default = np.abs(read_disparity(tmp_path / "default.tif") - whole)
    small = np.abs(read_disparity(tmp_path / "small.tif") - whole)
    assert default.mean() < 0.6 * small.mean() and default.max() < 0.6 * small.max(), \
        (default.mean(), small.mean(), default.max(), small.max())  # 0.13 vs 0.28 px, 1.3 vs 3.2 px
    assert np.abs(whole).max() > 1.0  # about real disparities


def test_overlap_0_runs_where_one_tile_covers_the_scene(lite_pair, tmp_path, capsys):
    w, _, whole = lite_pair
    assert _run(w, tmp_path / "zero.tif", "--tile", "512", "--overlap", "0") == 0
    assert json.loads(capsys.readouterr().out)["tiles"] == 1
    assert _run(w, tmp_path / "ref.tif", "--tile", "512", "--overlap", "64", "--quiet") == 0
    zero = read_disparity(tmp_path / "zero.tif")
    assert np.array_equal(zero, read_disparity(tmp_path / "ref.tif"))
    assert np.abs(zero - whole).max() < 1e-3  # one tile is the whole image


def test_quiet_prints_nothing(lite_pair, tmp_path, capsys):
    w, _, _ = lite_pair
    assert _run(w, tmp_path / "q.tif", "--quiet") == 0
    assert capsys.readouterr() == ("", "")
    assert main(["predict", "--model", "hmsmnet_lite.synth", "--left", str(w / "L.tif"), "--right",
                 str(w / "R.tif"), "--out-dir", str(tmp_path / "od"), "--quiet"]) == 0
    assert capsys.readouterr() == ("", "")
    assert (tmp_path / "od" / "L_disp.tif").is_file()
    assert _run(w, tmp_path / "loud.tif") == 0  # without --quiet: the JSON summary
    assert json.loads(capsys.readouterr().out)["height"] == 128


def test_one_tile_skips_the_overlap_measurement(lite_pair, tmp_path, capsys, monkeypatch):
    from rsadapt.predict import geometry

    w, _, _ = lite_pair
    calls = []
    monkeypatch.setattr(geometry, "border_reach", lambda *a, **k: calls.append(1) or 0)
    assert _run(w, tmp_path / "one.tif", "--quiet") == 0  # 128x512 in one 1024 px tile: no seam, nothing to measure
    assert calls == []


# -- item 14: free disk between the buffers and the outputs ------------------------------------------------
def test_free_disk_for_the_buffers_but_maybe_not_the_outputs_is_one_warning(tmp_path, capsys, monkeypatch):
    left, right = _textured(64, 96)
    write_tiff(tmp_path / "L.tif", left)
    write_tiff(tmp_path / "R.tif", right)
    buffers = 2 * 64 * 96 * 4
    _free(monkeypatch, buffers + 1000)  # the buffers fit; the 24 KB of uncompressed output may not
    assert main(P + ["--left", str(tmp_path / "L.tif"), "--right", str(tmp_path / "R.tif"), "--out",
                     str(tmp_path / "d.tif")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rsadapt: warning:") and "may fail for lack of space" in err
    assert read_disparity(tmp_path / "d.tif").shape == (64, 96)
    _free(monkeypatch, 10 * buffers)
    assert main(P + ["--left", str(tmp_path / "L.tif"), "--right", str(tmp_path / "R.tif"), "--out",
                     str(tmp_path / "d.tif")]) == 0
    assert capsys.readouterr().err == ""


# -- item 6: rsadapt.predict on a right view without data --------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image").eval()


def test_numpy_api_refuses_an_all_inf_right_view(tiny):
    left, right = _textured(40, 56)
    for bad, why in ((np.full(right.shape, np.inf, np.float32), "every pixel has a NaN / Inf band"),
                     (np.full(right.shape, -np.inf, np.float64), "every pixel has a NaN / Inf band"),
                     (np.zeros_like(right), "every pixel is nodata (all bands 0")):
        with pytest.raises(RsadaptError, match="right") as info:
            rsadapt.predict(tiny, left, bad)
        assert str(info.value) == f"rsadapt.predict: right (40x56) holds no data: {why}" + (
            ", or a NaN / Inf band); there is nothing to match the left view against" if "nodata" in why
            else "; there is nothing to match the left view against")
    with pytest.raises(RsadaptError, match=r"every pixel is nodata \(all bands 0 or 7"):
        rsadapt.predict(tiny, left, np.full(right.shape, 7, np.uint8), nodata=7)


def test_numpy_api_warns_once_per_view_about_nan_inf_pixels(tiny):
    left, right = _textured(40, 56)
    clean = rsadapt.predict(tiny, left, right)
    r = right.astype(np.float32)
    r[:, :10] = np.inf  # 400 pixels
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        d = rsadapt.predict(tiny, left, r)
    texts = [str(c.message) for c in caught if issubclass(c.category, RuntimeWarning)]
    assert texts == ["rsadapt.predict: right: 400 NaN/Inf pixel(s) of 2240 treated as nodata"]
    assert np.isfinite(d).all() and not np.array_equal(d, clean)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean pair: no warning, and the numbers of before
        again = rsadapt.predict(tiny, left, right)
    assert np.array_equal(again, clean)
