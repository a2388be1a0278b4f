"""I/O round trips (TIFF/GeoTIFF, PFM, KITTI PNG, PNG, NPZ), windowed reads, previews and bad inputs."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import rasterio
import tifffile
from affine import Affine

from rsadapt.errors import RsadaptError
from rsadapt.io import (image_info, open_raster, read_disparity, read_georef, read_image, read_kitti_png,
                        read_pfm, save_disparity_png, write_disparity_tiff, write_kitti_png, write_pfm, write_tiff)

GEOREF = {
    "ModelPixelScale": [0.3, 0.3, 0.0],
    "ModelTiepoint": [0.0, 0.0, 0.0, 435000.0, 3354000.0, 0.0],
    "GeoKeyDirectory": [1, 1, 0, 2, 1024, 0, 1, 1, 3072, 0, 1, 32617],
    "GeoAsciiParams": "WGS 84 / UTM zone 17N|",
}


def _signed_disparity(h=20, w=30, seed=0):
    d = np.random.default_rng(seed).uniform(-30, 32, (h, w)).astype(np.float32)
    d[3, 4] = 0.0
    d[min(5, h - 1), :7] = np.nan
    return d


def test_disparity_tiff_round_trip_with_nodata_and_georef(tmp_path):
    d = _signed_disparity()
    path = tmp_path / "disp.tif"
    write_disparity_tiff(path, d, nodata=-999, georef=GEOREF)
    with tifffile.TiffFile(path) as tif:  # what another tool (GDAL) sees
        page = tif.pages[0]
        raw = page.asarray()
        assert page.dtype == np.float32 and page.compression == 8  # deflate
        assert page.tags[42113].value == "-999"
        assert list(page.tags[33550].value) == GEOREF["ModelPixelScale"]
    assert np.all(raw[5, :7] == -999) and np.array_equal(raw[6:], d[6:])
    back = read_disparity(path)  # nodata from the GDAL_NODATA tag
    assert np.array_equal(np.isnan(back), np.isnan(d))
    assert np.array_equal(back[~np.isnan(d)], d[~np.isnan(d)]) and back[3, 4] == 0.0
    georef = read_georef(path)  # GDAL wrote the CRS its own way (more GeoKeys), the same place on Earth
    assert georef["GDAL_NODATA"] == "-999" and georef["ModelTiepoint"] == GEOREF["ModelTiepoint"]
    assert georef["ModelPixelScale"] == GEOREF["ModelPixelScale"] and "WGS 84 / UTM zone 17N" in georef["GeoAsciiParams"]
    with rasterio.open(path) as ds:
        assert ds.crs.to_epsg() == 32617 and ds.transform == Affine(0.3, 0, 435000.0, 0, -0.3, 3354000.0)
        assert ds.nodata == -999 and ds.profile["tiled"]
    info = image_info(path)
    assert (info.height, info.width, info.bands, info.dtype, info.bit_depth, info.nodata) == (20, 30, 1, "float32", 32, -999)
    # Carry the tags to a derived product with another nodata: ours wins over the input's.
    out = tmp_path / "carried.tif"
    write_disparity_tiff(out, np.zeros((20, 30)), nodata=float("nan"), georef=georef)
    assert read_georef(out) == {**georef, "GDAL_NODATA": "nan"}


def test_read_disparity_explicit_nodata_overrides(tmp_path):
    path = tmp_path / "cones_like.tif"
    tifffile.imwrite(path, np.array([[0, 1.25], [np.inf, 55]], np.float32))
    d = read_disparity(path, nodata=0)
    assert np.isnan(d[0, 0]) and np.isnan(d[1, 0]) and d[0, 1] == 1.25 and d[1, 1] == 55


def _manual_pfm(values: np.ndarray, big_endian: bool) -> bytes:
    magic = b"PF" if values.ndim == 3 else b"Pf"
    h, w = values.shape[:2]
    scale = b"1.0" if big_endian else b"-1.0"
    body = np.flipud(values).astype(">f4" if big_endian else "<f4").tobytes()  # bottom row first
    return magic + f"\n{w} {h}\n".encode() + scale + b"\n" + body


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("channels", [1, 3])
def test_pfm_reader_both_endiannesses(tmp_path, big_endian, channels):
    shape = (4, 5) if channels == 1 else (4, 5, 3)
    values = np.arange(np.prod(shape), dtype=np.float32).reshape(shape) - 7.5
    path = tmp_path / "x.pfm"
    path.write_bytes(_manual_pfm(values, big_endian))
    back = read_pfm(path)
    assert back.dtype == np.float32 and np.array_equal(back, values)  # top row first again
    assert image_info(path).bands == channels


@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_writer_round_trip(tmp_path, little_endian):
    d = _signed_disparity(6, 7)
    d[0, 0] = np.inf
    path = tmp_path / "d.pfm"
    write_pfm(path, d, little_endian=little_endian)
    assert path.read_bytes().startswith(b"Pf\n7 6\n" + (b"-1.0\n" if little_endian else b"1.0\n"))
    assert path.read_bytes() == _manual_pfm(d, big_endian=not little_endian)
    back = read_pfm(path)
    assert np.array_equal(back, d, equal_nan=True)
    assert np.isnan(read_disparity(path)[0, 0])  # inf = nodata (Motorcycle-style)


@pytest.mark.parametrize("content, match", [(b"P6\n3 2\n255\n", "magic"), (b"Pf\n3\n-1.0\n", "size"),
                                            (b"Pf\n3 2\nabc\n", "scale"), (b"Pf\n3 2\n0\n", "non-zero"),
                                            (b"Pf\n3 2\n-1.0\n" + b"\0" * 8, "truncated")])
def test_bad_pfm_names_the_file(tmp_path, content, match):
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(RsadaptError, match=match) as err:
        read_pfm(path)
    assert str(path) in str(err.value)


def test_kitti_png(tmp_path):
    path = tmp_path / "kitti.png"
    cv2.imwrite(str(path), np.array([[0, 256, 576], [65535, 1, 12800]], np.uint16))
    d = read_kitti_png(path)
    assert np.isnan(d[0, 0])
    assert d[0, 1:].tolist() == [1.0, 2.25] and d[1].tolist() == [65535 / 256, 1 / 256, 50.0]
    assert np.array_equal(read_disparity(path), d, equal_nan=True)
    # Round trip at 1/256 precision; NaN and non-positive values (unrepresentable) become 0 = nodata.
    src = np.array([[3.5, np.nan, -2.0], [0.0, 100.00390625, 7.1]], np.float32)
    out = tmp_path / "w.png"
    write_kitti_png(out, src)
    back = read_disparity(out)
    assert back[0, 0] == 3.5 and back[1, 1] == pytest.approx(100.00390625)
    assert abs(back[1, 2] - 7.1) <= 1 / 512
    assert np.isnan(back[0, 1:]).all() and np.isnan(back[1, 0])


def test_8bit_png_is_not_a_disparity(tmp_path):
    path = tmp_path / "gray.png"
    cv2.imwrite(str(path), np.zeros((3, 3), np.uint8))
    with pytest.raises(RsadaptError, match="not 16-bit"):
        read_disparity(path)


@pytest.mark.parametrize("layout", ["contig", "planar", "pages", "write_tiff_planar"])
def test_16bit_8band_tiff(tmp_path, layout):
    img = np.random.default_rng(2).integers(0, 2048, (24, 19, 8), dtype=np.uint16)  # 11-bit WV-3 DN
    path = tmp_path / "ms.tif"
    if layout == "contig":
        write_tiff(path, img)
    elif layout == "write_tiff_planar":
        write_tiff(path, img, planar=True)
    elif layout == "planar":
        tifffile.imwrite(path, np.moveaxis(img, 2, 0), photometric="minisblack", planarconfig="separate",
                         compression="deflate")
    else:  # one page per band, as some tools write
        tifffile.imwrite(path, np.moveaxis(img, 2, 0), photometric="minisblack", compression="deflate")
    back = read_image(path)
    assert back.dtype == np.uint16 and back.shape == (24, 19, 8) and np.array_equal(back, img)
    info = image_info(path)
    assert (info.height, info.width, info.bands, info.dtype, info.bit_depth) == (24, 19, 8, "uint16", 16)


def test_1band_uint8_tiff_and_rgb(tmp_path):
    gray = np.arange(35, dtype=np.uint8).reshape(5, 7)
    write_tiff(tmp_path / "g.tif", gray)
    back = read_image(tmp_path / "g.tif")
    assert back.shape == (5, 7, 1) and back.dtype == np.uint8 and np.array_equal(back[:, :, 0], gray)
    rgb = np.random.default_rng(3).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    write_tiff(tmp_path / "rgb.tif", rgb)
    assert np.array_equal(read_image(tmp_path / "rgb.tif"), rgb)


def test_float32_image_tiff(tmp_path):
    img = np.random.default_rng(4).normal(size=(6, 5, 3)).astype(np.float32)
    write_tiff(tmp_path / "f.tif", img)
    back = read_image(tmp_path / "f.tif")
    assert back.dtype == np.float32 and np.array_equal(back, img)


def test_png_jpeg_are_rgb(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red
    cv2.imwrite(str(tmp_path / "r.png"), rgb[..., ::-1])  # OpenCV writes BGR
    cv2.imwrite(str(tmp_path / "r.jpg"), rgb[..., ::-1])
    assert np.array_equal(read_image(tmp_path / "r.png"), rgb)
    jpg = read_image(tmp_path / "r.jpg").astype(int)
    assert jpg[..., 0].mean() > 190 and jpg[..., 2].mean() < 10
    info = image_info(tmp_path / "r.png")
    assert (info.height, info.width, info.bands, info.bit_depth) == (4, 6, 3, 8)


def test_npz(tmp_path):
    d = _signed_disparity(4, 5)
    np.savez(tmp_path / "a.npz", disp=d, other=np.zeros(3))
    np.savez_compressed(tmp_path / "b.npz", anything=d)
    np.savez(tmp_path / "c.npz", x=d, y=d)
    for name in ("a.npz", "b.npz"):
        assert np.array_equal(read_disparity(tmp_path / name), d, equal_nan=True)
    with pytest.raises(RsadaptError, match=r"c\.npz.*'disp'"):
        read_disparity(tmp_path / "c.npz")


def test_truncated_tiff_names_the_file(tmp_path):
    path = tmp_path / "big.tif"
    write_tiff(path, np.random.default_rng(5).integers(0, 65535, (64, 64, 3), dtype=np.uint16))
    data = path.read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(data[: len(data) // 2])
    for read in (read_image, read_disparity, lambda p: open_raster(p).read_window(0, 64, 0, 64)):
        with pytest.raises(RsadaptError, match="cannot read TIFF") as err:
            read(cut)
        assert str(cut) in str(err.value) and "\n" not in str(err.value)
    head = tmp_path / "head.tif"
    head.write_bytes(data[:40])
    with pytest.raises(RsadaptError, match=str(head)):
        image_info(head)


def test_missing_and_unsupported(tmp_path):
    with pytest.raises(RsadaptError, match=r"file not found: .*nope\.tif"):
        read_image(tmp_path / "nope.tif")
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(RsadaptError, match=r"unsupported image extension '\.bmp' for .*x\.bmp"):
        read_image(tmp_path / "x.bmp")
    (tmp_path / "broken.png").write_bytes(b"garbage")
    with pytest.raises(RsadaptError, match="broken.png"):
        read_image(tmp_path / "broken.png")


@pytest.mark.parametrize("engine", ["auto", "tifffile"])
@pytest.mark.parametrize("kind, mode", [("raw", "memmap"), ("strips", "gdal"), ("tiles", "gdal"),
                                        ("planar_strips", "gdal"), ("pages", "whole"), ("raw_pages", "memmap")])
def test_open_raster_windows(tmp_path, kind, mode, engine):
    """Compressed single-image TIFFs are read by GDAL; tifffile decodes the same segments when asked."""
    if engine == "tifffile" and mode == "gdal":
        mode = "segments"
    img = np.random.default_rng(6).integers(0, 4096, (70, 90, 4), dtype=np.uint16)
    path = tmp_path / f"{kind}.tif"
    planes = np.moveaxis(img, 2, 0)
    if kind == "raw":
        tifffile.imwrite(path, img, photometric="minisblack", planarconfig="contig")
    elif kind == "strips":
        tifffile.imwrite(path, img, photometric="minisblack", planarconfig="contig", compression="deflate", rowsperstrip=8)
    elif kind == "tiles":
        tifffile.imwrite(path, img, photometric="minisblack", planarconfig="contig", compression="deflate", tile=(32, 32))
    elif kind == "planar_strips":
        tifffile.imwrite(path, planes, photometric="minisblack", planarconfig="separate", compression="deflate",
                         rowsperstrip=16)
    elif kind == "pages":
        tifffile.imwrite(path, planes, photometric="minisblack", compression="deflate")
    else:
        tifffile.imwrite(path, planes, photometric="minisblack")
    with open_raster(path, engine=engine) as raster:
        assert raster.mode == mode and raster.shape == (70, 90, 4) and raster.dtype == np.uint16
        for y0, y1, x0, x1 in [(0, 70, 0, 90), (5, 41, 30, 67), (63, 70, 89, 90), (31, 33, 31, 33)]:
            assert np.array_equal(raster.read_window(y0, y1, x0, x1), img[y0:y1, x0:x1])
        with pytest.raises(RsadaptError, match=r"outside .*70x90"):
            raster.read_window(0, 71, 0, 10)


def test_preview_signed_diverging_centred_on_zero(tmp_path):
    d = np.zeros((60, 80), np.float32)
    d[:, :20] = -10
    d[:, 60:] = 10
    d[0, 40] = np.nan
    path = tmp_path / "p.png"
    rgb = save_disparity_png(path, d, nodata_color=(0, 255, 0))
    assert np.array_equal(read_image(path), rgb)
    assert rgb.shape[0] == 60 and rgb.shape[1] > 80  # colour bar appended
    neg, zero, pos = rgb[30, 5].astype(int), rgb[30, 40].astype(int), rgb[30, 70].astype(int)
    assert neg[2] > neg[0] + 50 and pos[0] > pos[2] + 50  # blue below 0, red above
    assert zero.min() > 220  # 0 is the neutral middle of the symmetric scale
    assert rgb[0, 40].tolist() == [0, 255, 0]
    bar = rgb[:, 80:]
    bar_col = bar[:, np.argmax(np.abs(bar.astype(int) - 255).sum(axis=(0, 2)))].astype(int)
    assert bar_col[0, 0] > bar_col[0, 2] and bar_col[-1, 2] > bar_col[-1, 0]  # +vmax at the top
    assert bar_col[30].min() > 220
    # An all-positive map uses the sequential colormap from 0.
    rgb_pos = save_disparity_png(tmp_path / "q.png", np.abs(d), colorbar=False)
    assert rgb_pos.shape == (60, 80, 3) and not np.array_equal(rgb_pos[30, 5], rgb[30, 5])
