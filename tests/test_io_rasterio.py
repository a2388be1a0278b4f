"""GDAL-grade raster I/O (issue 13): GeoTIFFs written by GDAL with CRS, transform, RPCs, metadata and nodata at
1/3/8 bands and 8/11/16-bit / float32, read whole and by window through rsadapt.io; disparity outputs that keep
all of it, tiled (and cloud-optimized when asked); JPEG2000, VRT and NITF made here; bad inputs."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import tifffile

rasterio = pytest.importorskip("rasterio")
import rasterio.shutil  # noqa: E402, F811 - the submodule of the module importorskip returned
from affine import Affine  # noqa: E402
from rasterio.rpc import RPC  # noqa: E402

from rsadapt.errors import RsadaptError  # noqa: E402
from rsadapt.io import (GeoTiffWriter, image_info, open_raster, read_disparity, read_georef, read_image,  # noqa: E402
                        write_disparity_tiff, write_geotiff, write_tiff)

pytestmark = pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")

H, W = 70, 90
TRANSFORM = Affine(0.3, 0.0, 435000.0, 0.0, -0.3, 3354000.0)
METADATA = {"ACQUISITION_DATE": "2015-11-02T16:03:00Z", "SENSOR": "WV03", "SUN_ELEVATION": "41.2"}


def _rpc(seed=0) -> RPC:
    rng = np.random.default_rng(seed)

    def coef(first=None):
        c = [float(v) for v in rng.normal(scale=0.01, size=20)]
        if first is not None:
            c[0] = first
        return c

    return RPC(height_off=31.0, height_scale=501.0, lat_off=30.3125, lat_scale=0.0487, line_den_coeff=coef(1.0),
               line_num_coeff=coef(), line_off=1024.5, line_scale=1100.0, long_off=-81.6621, long_scale=0.0612,
               samp_den_coeff=coef(1.0), samp_num_coeff=coef(), samp_off=1000.25, samp_scale=1050.0, err_bias=0.5,
               err_rand=0.25)


def _same_rpc(a: RPC, b: RPC, rtol=1e-12) -> bool:
    da, db = a.to_dict(), b.to_dict()
    return da.keys() == db.keys() and all(np.allclose(da[k], db[k], rtol=rtol, atol=0) for k in da)


def _image(bands, dtype, seed=1):
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.normal(100, 30, (H, W, bands)).astype(dtype)
    top = 2047 if dtype == "uint16" else 255  # 11-bit WorldView DN in uint16
    return rng.integers(1, top + 1, (H, W, bands), dtype=dtype)


def _gdal_geotiff(path, img, *, nodata, tiled=True, compress="deflate", rpc=True, **options):
    """A GeoTIFF as GDAL (rasterio) writes satellite products: CRS, transform, RPCs, metadata, nodata."""
    profile = dict(driver="GTiff", width=img.shape[1], height=img.shape[0], count=img.shape[2], dtype=img.dtype.name,
                   crs="EPSG:32617", transform=TRANSFORM, nodata=nodata, **options)
    if tiled:
        profile.update(tiled=True, blockxsize=32, blockysize=32)
    if compress:
        profile["compress"] = compress
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(np.moveaxis(img, 2, 0))
        if rpc:
            ds.rpcs = _rpc()
        ds.update_tags(**METADATA)
    return path


def _check_output_geo(path, *, rpc=None, transform=TRANSFORM, crs_epsg=32617, metadata=METADATA, nodata=-999.0):
    rpc = _rpc() if rpc is None else rpc
    with rasterio.open(path) as ds:
        assert ds.crs.to_epsg() == crs_epsg and ds.transform.almost_equals(transform, precision=1e-9)
        assert ds.rpcs is not None and _same_rpc(ds.rpcs, rpc)
        assert {k: ds.tags()[k] for k in metadata} == metadata
        assert ds.nodata == nodata or (np.isnan(nodata) and np.isnan(ds.nodata))
        assert ds.profile["tiled"] and ds.block_shapes[0] == (256, 256) and ds.compression.name == "deflate"
        return ds.tags(ns="IMAGE_STRUCTURE"), [ds.overviews(1)]


@pytest.mark.parametrize("bands, dtype, nodata", [(1, "uint8", 0), (3, "uint8", 0), (8, "uint16", 0),
                                                  (1, "float32", -9999.0), (3, "uint16", None)])
@pytest.mark.parametrize("layout", ["tiled_deflate", "strips_raw", "strips_lzw_planar"])
def test_gdal_geotiff_read_whole_and_windows(tmp_path, bands, dtype, nodata, layout):
    img = _image(bands, dtype)
    img[0, :5] = nodata if nodata is not None else img[0, :5]
    opts = {"tiled_deflate": {}, "strips_raw": {"tiled": False, "compress": None},
            "strips_lzw_planar": {"tiled": False, "compress": "lzw", "interleave": "band"}}[layout]
    path = _gdal_geotiff(tmp_path / "in.tif", img, nodata=nodata, **opts)
    back = read_image(path)
    assert back.dtype == np.dtype(dtype) and back.shape == (H, W, bands) and np.array_equal(back, img)
    for engine in ("auto", "rasterio"):
        with open_raster(path, engine=engine) as r:
            assert r.mode == ("memmap" if layout == "strips_raw" and engine == "auto" else "gdal")
            assert r.shape == (H, W, bands) and r.dtype == np.dtype(dtype)
            for y0, y1, x0, x1 in [(0, H, 0, W), (5, 41, 30, 67), (H - 1, H, W - 1, W), (31, 33, 31, 33)]:
                assert np.array_equal(r.read_window(y0, y1, x0, x1), img[y0:y1, x0:x1])
    info = image_info(path)
    assert (info.height, info.width, info.bands, info.dtype) == (H, W, bands, dtype)
    assert info.nodata == (None if nodata is None else float(nodata))
    georef = read_georef(path)
    assert len(georef["RPCCoefficient"]) == 92 and "SENSOR" in georef["GDAL_METADATA"]
    if bands == 1 and dtype == "float32":
        disp = read_disparity(path)  # nodata from the file
        assert np.isnan(disp[0, :5]).all() and np.array_equal(disp[1:], img[1:, :, 0])


def test_11bit_packed_geotiff(tmp_path):
    img = _image(4, "uint16")
    path = _gdal_geotiff(tmp_path / "nbits.tif", img, nodata=None, NBITS=11)
    with tifffile.TiffFile(path) as tif:
        assert tif.pages[0].bitspersample == 11  # packed: tifffile alone cannot decode it here
    assert np.array_equal(read_image(path), img)
    with open_raster(path) as r:
        assert r.mode == "gdal" and np.array_equal(r.read_window(10, 20, 3, 77), img[10:20, 3:77])
    assert image_info(path).bit_depth == 11


@pytest.mark.parametrize("cog", [False, True])
def test_disparity_output_keeps_crs_transform_rpc_metadata(tmp_path, cog):
    left = _gdal_geotiff(tmp_path / "left.tif", _image(3, "uint16"), nodata=0)
    disp = np.random.default_rng(3).uniform(-20, 20, (600, 520)).astype(np.float32)  # overviews need > 256 px
    disp[10, 10:20] = np.nan
    disp[11, 11] = 0.0
    out = tmp_path / "out" / "disp.tif"
    write_disparity_tiff(out, disp, nodata=-999.0, georef=read_georef(left), cog=cog)
    structure, (overviews,) = _check_output_geo(out)
    assert (structure.get("LAYOUT") == "COG") == cog
    # COG overviews halve the size until it fits one 256 block: 600x520 -> 300x260 -> 150x130
    assert overviews == ([2, 4] if cog else [])
    back = read_disparity(out)
    assert np.array_equal(np.isnan(back), np.isnan(disp)) and np.array_equal(back[~np.isnan(disp)], disp[~np.isnan(disp)])
    with tifffile.TiffFile(out) as tif:  # the two tags issue 13 named, as another TIFF reader sees them
        tags = tif.pages[0].tags
        assert len(tags[50844].value) == 92 and "<Item name=\"SENSOR\">WV03</Item>" in tags[42112].value
        assert tags[42113].value == "-999" and tif.pages[0].is_tiled
    assert list(tmp_path.joinpath("out").iterdir()) == [out]  # no temp or sidecar left


def test_image_writer_carries_everything_and_streams_tiles(tmp_path):
    src = _gdal_geotiff(tmp_path / "src.tif", _image(8, "uint16"), nodata=0)
    georef = read_georef(src)
    img = _image(8, "uint16", seed=5)
    write_tiff(tmp_path / "copy.tif", img, georef=georef, nodata=0)
    _check_output_geo(tmp_path / "copy.tif", nodata=0.0)
    assert np.array_equal(read_image(tmp_path / "copy.tif"), img)
    # Row-major tiles (as a tiled predictor emits them), smaller at the right and bottom edges.
    d = np.random.default_rng(6).normal(size=(300, 530)).astype(np.float32)
    tiles = (d[y:y + 256, x:x + 256] for y in range(0, 300, 256) for x in range(0, 530, 256))
    write_geotiff(tmp_path / "tiles.tif", tiles, shape=d.shape, dtype=np.float32, georef=georef, nodata=-999.0)
    _check_output_geo(tmp_path / "tiles.tif")
    assert np.array_equal(read_image(tmp_path / "tiles.tif")[..., 0], d)
    bad = (np.zeros((256, 200), np.float32) for _ in range(6))
    with pytest.raises(RsadaptError, match=r"bad\.tif: tile at row 0, col 0 has shape \(256, 200\)"):
        write_geotiff(tmp_path / "bad.tif", bad, shape=d.shape, dtype=np.float32)
    assert not (tmp_path / "bad.tif").exists()


def test_failed_write_keeps_the_old_file(tmp_path):
    out = tmp_path / "d.tif"
    write_disparity_tiff(out, np.ones((40, 50), np.float32))
    before = out.read_bytes()
    with pytest.raises(RuntimeError, match="interrupted"):
        with GeoTiffWriter(out, 40, 50) as w:
            w.write(0, 0, np.zeros((20, 50), np.float32))
            raise RuntimeError("interrupted")
    with pytest.raises(RsadaptError, match=r"d\.tif: block of shape \(5, 60, 1\) at row 0, col 0 does not fit"):
        with GeoTiffWriter(out, 40, 50) as w:
            w.write(0, 0, np.zeros((5, 60), np.float32))
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["d.tif"]


def test_jpeg2000_vrt_nitf(tmp_path):
    img = _image(3, "uint16")
    src = _gdal_geotiff(tmp_path / "src.tif", img, nodata=0)
    made = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with rasterio.Env() as env:
            drivers = env.drivers()
        if "JP2OpenJPEG" in drivers:
            made["jp2"] = rasterio.shutil.copy(src, tmp_path / "s.jp2", driver="JP2OpenJPEG", REVERSIBLE="YES",
                                               QUALITY="100", BLOCKXSIZE="32", BLOCKYSIZE="32")
        made["vrt"] = rasterio.shutil.copy(src, tmp_path / "s.vrt", driver="VRT")
        made["ntf"] = rasterio.shutil.copy(src, tmp_path / "s.ntf", driver="NITF")
    assert "JP2OpenJPEG" in drivers  # rasterio's wheels ship OpenJPEG: JPEG2000 is tested, never skipped silently
    for ext in made:
        path = tmp_path / f"s.{ext}"
        assert np.array_equal(read_image(path), img), ext
        with open_raster(path) as r:
            assert r.mode == "gdal" and np.array_equal(r.read_window(9, 50, 33, 88), img[9:50, 33:88])
            with pytest.raises(RsadaptError, match=rf"outside .*s\.{ext} of size 70x90"):
                r.read_window(60, 71, 0, 10)
        info = image_info(path)
        assert (info.height, info.width, info.bands, info.dtype, info.nodata) == (H, W, 3, "uint16", 0.0)
        with rasterio.open(path) as ds:  # what GDAL sees in the input is what the output keeps
            want_rpc, want_transform, want_meta = ds.rpcs, ds.transform, {k: ds.tags()[k] for k in METADATA
                                                                          if k in ds.tags()}
        assert want_rpc is not None and want_meta, ext
        out = tmp_path / f"d_{ext}.tif"
        write_disparity_tiff(out, np.zeros((H, W), np.float32), georef=read_georef(path))
        _check_output_geo(out, rpc=want_rpc, transform=want_transform, metadata=want_meta)


def test_rpc_sidecar_of_a_plain_tiff(tmp_path):
    """WorldView deliveries keep their RPCs in a .RPB beside the TIFF: GDAL finds them, outputs keep them."""
    img = _image(1, "uint16")
    path = tmp_path / "scene.tif"
    with rasterio.open(path, "w", driver="GTiff", width=W, height=H, count=1, dtype="uint16", PROFILE="BASELINE") as ds:
        ds.write(img[..., 0], 1)
        ds.rpcs = _rpc()
    assert (tmp_path / "scene.RPB").is_file()
    with tifffile.TiffFile(path) as tif:
        assert 50844 not in tif.pages[0].tags
    out = tmp_path / "d.tif"
    write_disparity_tiff(out, np.zeros((H, W), np.float32), georef=read_georef(path))
    with rasterio.open(out) as ds:
        assert _same_rpc(ds.rpcs, _rpc(), rtol=1e-9)  # the .RPB holds ASCII coefficients


def test_engines_agree_and_tifffile_keeps_the_odd_dtypes(tmp_path):
    img = _image(3, "float32")
    path = _gdal_geotiff(tmp_path / "f.tif", img, nodata=None, rpc=False)
    a, b = read_image(path, engine="tifffile"), read_image(path, engine="rasterio")
    assert np.array_equal(a, img) and np.array_equal(b, img)
    half = img.astype(np.float16)  # GDAL 3.10 has no float16 GeoTIFF: tifffile writes it
    write_tiff(tmp_path / "h.tif", half)
    assert read_image(tmp_path / "h.tif").dtype == np.float16 and np.array_equal(read_image(tmp_path / "h.tif"), half)
    with pytest.raises(RsadaptError, match="unknown raster engine 'gdal'"):
        read_image(path, engine="gdal")


@pytest.mark.parametrize("name, content, match", [
    ("missing.jp2", None, r"file not found: .*missing\.jp2"),
    ("junk.jp2", b"\x00\x00\x00\x0cjP  \r\n\x87\n" + b"\x00" * 40, r"cannot read image .*junk\.jp2"),
    ("text.ntf", b"this is not a NITF file at all" * 10, r"cannot read image .*text\.ntf"),
    ("broken.vrt", b"<VRTDataset rasterXSize='10'>", r"cannot read image .*broken\.vrt"),
    ("image.webp", b"RIFF", r"unsupported image extension '\.webp' for .*image\.webp"),
])
def test_bad_gdal_inputs_are_one_line_errors(tmp_path, name, content, match):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    for read in (read_image, image_info, open_raster):
        with pytest.raises(RsadaptError, match=match) as err:
            read(path)
        assert "\n" not in str(err.value)


def test_window_out_of_bounds_names_the_file(tmp_path):
    path = _gdal_geotiff(tmp_path / "w.tif", _image(1, "uint8"), nodata=None, rpc=False)
    with open_raster(path) as r:
        for window in [(0, H + 1, 0, 5), (-1, 3, 0, 5), (0, 3, 5, 5), (0, 3, W - 1, W + 10)]:
            with pytest.raises(RsadaptError, match=rf"window rows .* outside .*w\.tif of size {H}x{W}"):
                r.read_window(*window)


def test_truncated_nitf_reads_its_header_and_refuses_its_pixels(tmp_path):
    src = _gdal_geotiff(tmp_path / "src.tif", _image(3, "uint16"), nodata=0, rpc=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rasterio.shutil.copy(src, tmp_path / "full.ntf", driver="NITF")
    data = (tmp_path / "full.ntf").read_bytes()
    cut = tmp_path / "cut.ntf"
    cut.write_bytes(data[: len(data) - H * W])
    assert image_info(cut).height == H  # the header is whole
    with pytest.raises(RsadaptError, match=r"cannot read image .*cut\.ntf: .*(read|Read)") as err:
        read_image(cut)
    assert "\n" not in str(err.value) and "previous exception" not in str(err.value)


def test_tifffile_extratags_carry_rpc_and_metadata(tmp_path):
    """Writers that stream with tifffile (``georef_extratags``) keep the RPC and GDAL_METADATA tags too."""
    from rsadapt.io import georef_extratags

    left = _gdal_geotiff(tmp_path / "left.tif", _image(1, "uint8"), nodata=0)
    out = tmp_path / "d.tif"
    tifffile.imwrite(out, np.zeros((H, W), np.float32), tile=(32, 32), photometric="minisblack",
                     extratags=georef_extratags(read_georef(left), nodata=-999.0))
    with rasterio.open(out) as ds:
        assert _same_rpc(ds.rpcs, _rpc()) and ds.tags()["SENSOR"] == "WV03" and ds.nodata == -999.0
        assert ds.crs.to_epsg() == 32617 and ds.transform == TRANSFORM


def test_folder_dataset_pairs_gdal_formats(tmp_path):
    """A user's folder of JPEG2000 / NITF pairs is a dataset like one of TIFFs (the folder reader lists every
    format rsadapt.io reads)."""
    import rsadapt

    img = _image(3, "uint16")
    src = _gdal_geotiff(tmp_path / "src.tif", img, nodata=0)
    for view in ("left", "right"):
        (tmp_path / "pairs" / view).mkdir(parents=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rasterio.shutil.copy(src, tmp_path / "pairs" / view / "a.ntf", driver="NITF")
            rasterio.shutil.copy(src, tmp_path / "pairs" / view / "b.vrt", driver="VRT")
        np.save(tmp_path / "pairs" / view / "cache.npy", np.zeros(3))  # not an image of the folder
    ds = rsadapt.load_dataset(f"folder:{tmp_path / 'pairs'}")
    assert len(ds) == 2
    s = ds[0]
    assert np.array_equal(s["left"].numpy().transpose(1, 2, 0), img.astype(np.float32))


def test_an_output_whose_folder_is_a_file_is_a_one_line_error(tmp_path):
    from rsadapt.io import write_disparity_tiff

    (tmp_path / "f").write_text("a file")
    with pytest.raises(RsadaptError, match=r"cannot write output into .*f: it is a file, not a folder"):
        write_disparity_tiff(tmp_path / "f" / "d.tif", np.zeros((8, 8), np.float32))
    assert (tmp_path / "f").read_text() == "a file"


def test_whole_reads_over_the_memory_limit_are_refused_with_one_line_for_tiff_and_gdal_formats(tmp_path, monkeypatch):
    """The TIFF reader and the GDAL reader (here an ERDAS .img) share the whole-read limit: 48×64×3
    uint16 is 18 KiB, refused under a 16 KiB limit with a line naming the file, the size and where the
    limit comes from, read under a 32 KiB one; windows of the same file stay readable."""
    img = np.ascontiguousarray(_image(3, np.uint16)[:48, :64])
    tif, hfa = tmp_path / "big.tif", tmp_path / "big.img"
    tifffile.imwrite(tif, img, photometric="rgb")
    with rasterio.open(hfa, "w", driver="HFA", width=64, height=48, count=3, dtype="uint16") as ds:
        ds.write(np.moveaxis(img, -1, 0))
    monkeypatch.setenv("RSADAPT_MEMORY_LIMIT", "16K")
    for path, kind in ((tif, "TIFF "), (hfa, "")):
        with pytest.raises(RsadaptError) as err:
            read_image(path)
        line = str(err.value)
        assert "\n" not in line and f"cannot read {kind}{path}" in line and "48x64x3" in line, line
        assert "$RSADAPT_MEMORY_LIMIT" in line and "reading it whole" in line
        with open_raster(path) as raster:
            assert np.array_equal(raster.read_window(0, 8, 0, 8), img[:8, :8])
    monkeypatch.setenv("RSADAPT_MEMORY_LIMIT", "32K")
    for path in (tif, hfa):
        assert np.array_equal(read_image(path), img)


def test_a_corrupt_block_read_through_gdal_names_gdals_own_reason(tmp_path):
    """A window over a corrupted deflate tile: one line naming the file and the codec's reason from
    the chain under rasterio's wrapper error (not only "IReadBlock failed")."""
    path = tmp_path / "corrupt.tif"
    img = np.moveaxis(_image(3, np.uint8)[:64, :64], -1, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with rasterio.open(path, "w", driver="GTiff", width=64, height=64, count=3, dtype="uint8", tiled=True,
                           blockxsize=16, blockysize=16, compress="deflate") as ds:
            ds.write(img)
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 600] = b"\x55" * 600
    path.write_bytes(bytes(data))
    with open_raster(path, engine="rasterio") as raster:
        with pytest.raises(RsadaptError) as err:
            raster.read_window(0, 64, 0, 64)
    line = str(err.value)
    assert "\n" not in line and str(path) in line and "decod" in line.lower(), line
