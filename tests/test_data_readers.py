"""Dataset readers and spec strings on the shared real tiles and on small files the tests write."""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import torch

import rsadapt
from rsadapt.data.files import write_kitti_png, write_pfm
from rsadapt.errors import RsadaptError

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
US3D = SHARED / "us3d-jax"
CONES = SHARED / "middlebury-cones"


def needs(path: Path):
    return pytest.mark.skipif(not path.is_dir(), reason=f"shared data {path} not present")


def one_line_error(spec_or_call, *fragments):
    with pytest.raises(RsadaptError) as info:
        spec_or_call() if callable(spec_or_call) else rsadapt.load_dataset(spec_or_call)[0]
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert str(fragment) in message, message
    return message


@needs(US3D)
def test_us3d_shared_tiles_nodata_and_signs():
    ds = rsadapt.load_dataset(f"us3d:{US3D}")
    assert len(ds) == 4 and ds.has_disparity and ds.bands == 3 and ds.bit_depth == 8
    assert ds.domains() == [("Jacksonville", "WorldView-3")] * 4
    for i in (0, 1):
        s = ds[i]
        raw = tifffile.imread(str(US3D / "disp" / f"{s['meta']['id']}_LEFT_DSP.tif"))
        disp = s["disp"][0].numpy()
        assert s["left"].dtype == torch.float32 and s["left"].shape == (3, 1024, 1024)
        np.testing.assert_array_equal(np.isnan(disp), raw == -999)
        np.testing.assert_array_equal(s["valid"][0].numpy(), raw != -999)
        assert (disp < 0).sum() == ((raw < 0) & (raw != -999)).sum() > 0
        assert (disp == 0).sum() == (raw == 0).sum()  # 0 is a valid disparity
        np.testing.assert_array_equal(disp[raw != -999], raw[raw != -999])
        left = tifffile.imread(str(US3D / "left" / f"{s['meta']['id']}_LEFT_RGB.tif"))
        np.testing.assert_array_equal(s["left"].permute(1, 2, 0).numpy(), left.astype(np.float32))
        assert s["meta"]["nodata"] == -999 and s["meta"]["city"] == "Jacksonville"
        assert len(s["meta"]["files"].split(";")) == 3


@needs(US3D)
def test_us3d_pairs_by_tile_name_anywhere(tmp_path):
    # the release layout: images in track2-data/, truth in track2-truth/ (nested differently)
    (tmp_path / "track2-data" / "x").mkdir(parents=True)
    (tmp_path / "track2-truth").mkdir()
    for f in sorted((US3D / "left").iterdir())[:2] + sorted((US3D / "right").iterdir())[:2]:
        (tmp_path / "track2-data" / "x" / f.name).symlink_to(f.resolve())
    for f in sorted((US3D / "disp").iterdir())[:2]:
        (tmp_path / "track2-truth" / f.name).symlink_to(f.resolve())
    ds = rsadapt.load_dataset(f"us3d:{tmp_path}")
    ref = rsadapt.load_dataset(f"us3d:{US3D}?limit=2")
    assert [r.id for r in ds.records] == [r.id for r in ref.records]
    assert torch.equal(ds[1]["disp"].nan_to_num(-1), ref[1]["disp"].nan_to_num(-1))


@needs(US3D)
def test_list_and_folder_specs_give_identical_samples(tmp_path):
    (tmp_path / "img").mkdir()
    lines = ["# left right disp"]
    for tile in sorted(p.name[:-13] for p in (US3D / "left").iterdir())[:2]:
        names = (f"left/{tile}_LEFT_RGB.tif", f"right/{tile}_RIGHT_RGB.tif", f"disp/{tile}_LEFT_DSP.tif")
        for n in names:
            (tmp_path / "img" / Path(n).name).symlink_to((US3D / n).resolve())
        lines.append("  ".join(f"img/{Path(n).name}" for n in names) + "  # relative to the list")
    (tmp_path / "pairs.txt").write_text("\n".join(lines) + "\n")
    listed = rsadapt.load_dataset(f"list:{tmp_path / 'pairs.txt'}?nodata=-999")
    folder = rsadapt.load_dataset(f"folder:{US3D}?nodata=-999&limit=2")
    assert len(listed) == len(folder) == 2
    for a, b in zip(listed, folder):
        for key in ("left", "right", "valid"):
            assert torch.equal(a[key], b[key])
        assert torch.equal(a["disp"].nan_to_num(12345.0), b["disp"].nan_to_num(12345.0))
        assert a["meta"]["id"] == b["meta"]["id"] and a["meta"]["city"] == b["meta"]["city"] == "Jacksonville"


@needs(CONES)
def test_cones_through_middlebury_with_nodata_zero():
    s = rsadapt.load_dataset(f"middlebury:{CONES}?nodata=0")[0]
    raw = tifffile.imread(str(CONES / "Cones_LEFT_GT.tif"))
    assert s["left"].shape == (1, 375, 450) and "disp_right" in s
    np.testing.assert_array_equal(s["valid"][0].numpy(), raw != 0)
    assert float(np.nanmax(s["disp"].numpy())) == raw.max() == 55.0
    # ground truth obeys the convention: d_l(x) ≈ d_r(x − d_l(x)) where visible
    occl = cv2.imread(str(CONES / "Occlusion_LEFT.png"), cv2.IMREAD_GRAYSCALE) == 0
    dl, dr = s["disp"][0].numpy(), s["disp_right"][0].numpy()
    ys, xs = np.nonzero(np.isfinite(dl) & ~occl)
    xr = np.round(xs - dl[ys, xs]).astype(int)
    ok = (xr >= 0)
    diff = np.abs(dl[ys[ok], xs[ok]] - dr[ys[ok], xr[ok]])
    assert np.nanmedian(diff) <= 0.25


def test_middlebury2014_sceneflow_kitti_whu_files(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    disp = rng.uniform(0, 10, (20, 30)).astype(np.float32)
    disp[0, :5] = np.inf
    # Middlebury 2014: im0/im1.png + disp0.pfm (inf = nodata)
    scene = tmp_path / "mb" / "Motorcycle-perfect"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "im0.png"), img)
    cv2.imwrite(str(scene / "im1.png"), img[::-1])
    write_pfm(scene / "disp0.pfm", disp)
    s = rsadapt.load_dataset(f"middlebury:{tmp_path / 'mb'}")[0]
    assert s["meta"]["id"] == "Motorcycle-perfect"
    np.testing.assert_array_equal(s["left"].permute(1, 2, 0).numpy(), img[..., ::-1])  # RGB order
    np.testing.assert_array_equal(np.isnan(s["disp"][0].numpy()), ~np.isfinite(disp))
    np.testing.assert_allclose(s["disp"][0].numpy()[1:], disp[1:])  # PFM rows stored bottom-up
    # SceneFlow
    for view in ("left", "right"):
        (tmp_path / "sf" / "frames_cleanpass" / "TRAIN" / "A" / "0000" / view).mkdir(parents=True)
        (tmp_path / "sf" / "disparity" / "TRAIN" / "A" / "0000" / view).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "sf" / "frames_cleanpass" / "TRAIN" / "A" / "0000" / view / "0006.png"), img)
        write_pfm(tmp_path / "sf" / "disparity" / "TRAIN" / "A" / "0000" / view / "0006.pfm", disp + (view == "right"))
    s = rsadapt.load_dataset(f"sceneflow:{tmp_path / 'sf'}")[0]
    np.testing.assert_allclose(s["disp"][0].numpy()[1:], disp[1:])
    np.testing.assert_allclose(s["disp_right"][0].numpy()[1:], disp[1:] + 1)
    # KITTI 2015
    for d in ("image_2", "image_3", "disp_occ_0"):
        (tmp_path / "kitti" / "training" / d).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "kitti" / "training" / "image_2" / "000000_10.png"), img)
    cv2.imwrite(str(tmp_path / "kitti" / "training" / "image_3" / "000000_10.png"), img)
    kd = disp.copy()
    kd[2, 3] = 0  # no LiDAR return
    write_kitti_png(tmp_path / "kitti" / "training" / "disp_occ_0" / "000000_10.png", kd)
    s = rsadapt.load_dataset(f"kitti:{tmp_path / 'kitti'}")[0]
    got = s["disp"][0].numpy()
    assert np.isnan(got[2, 3]) and np.isnan(got[0, 0])
    expected = np.round(disp * 256) / 256
    expected[2, 3] = np.nan
    np.testing.assert_allclose(got[1:], expected[1:], atol=1e-6)
    # WHU-Stereo, one split selected
    for split in ("train", "test"):
        for d in ("left", "right", "disp"):
            (tmp_path / "whu" / split / d).mkdir(parents=True)
        tifffile.imwrite(tmp_path / "whu" / split / "left" / "KM_left_1.tiff", img[..., 0])
        tifffile.imwrite(tmp_path / "whu" / split / "right" / "KM_right_1.tiff", img[..., 1])
        tifffile.imwrite(tmp_path / "whu" / split / "disp" / "KM_disparity_1.tiff", disp - 5)
    ds = rsadapt.load_dataset(f"whu:{tmp_path / 'whu'}:test")
    assert len(ds) == 1 and ds.domains() == [("Kunming", "GaoFen-7")] and ds.bands == 1
    assert len(rsadapt.load_dataset(f"whu:{tmp_path / 'whu'}")) == 2
    assert float(np.nanmin(ds[0]["disp"].numpy())) < 0  # signed values intact


def _write_pair(root: Path, name: str, left, right, disp=None):
    for sub, a in (("left", left), ("right", right), ("disp", disp)):
        if a is not None:
            (root / sub).mkdir(parents=True, exist_ok=True)
            tifffile.imwrite(root / sub / f"{name}.tif", a)


def test_bad_inputs_are_one_line_errors_naming_the_file(tmp_path):
    img = np.full((16, 16), 7, np.uint8)
    _write_pair(tmp_path / "a", "p0", img, np.zeros((16, 12), np.uint8))
    one_line_error(f"folder:{tmp_path / 'a'}", "p0.tif", "does not match")
    _write_pair(tmp_path / "b", "p0", img, img, np.zeros((8, 16), np.float32))
    one_line_error(f"folder:{tmp_path / 'b'}", str(tmp_path / "b" / "disp" / "p0.tif"), "disparity size")
    _write_pair(tmp_path / "c", "p0", img, img)
    data = (tmp_path / "c" / "left" / "p0.tif").read_bytes()
    (tmp_path / "c" / "left" / "p0.tif").write_bytes(data[: len(data) // 3])
    one_line_error(f"folder:{tmp_path / 'c'}", "p0.tif")
    one_line_error(f"nosuch:{tmp_path}", "nosuch")
    one_line_error(f"folder:{tmp_path / 'b'}?colour=1", "colour")
    one_line_error(f"us3d:{tmp_path}", "no stereo pairs", str(tmp_path))
    one_line_error(f"folder:{tmp_path / 'b'}?bands=0,3", "p0.tif", "bands")
    ds = rsadapt.load_dataset(f"folder:{tmp_path / 'b'}?gt=0")
    one_line_error(lambda: ds.check_band_count((3, 8)), "p0.tif", "1 band")
    (tmp_path / "l.txt").write_text("x.tif\n")
    one_line_error(f"list:{tmp_path / 'l.txt'}", "l.txt:1")


def test_all_nodata_sample_is_skipped_with_warning(tmp_path):
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)
    _write_pair(tmp_path, "p0", img, img, np.full((16, 16), -999, np.float32))
    _write_pair(tmp_path, "p1", img, img, np.where(img > 100, 3.0, -999).astype(np.float32))
    ds = rsadapt.load_dataset(f"folder:{tmp_path}?nodata=-999")
    with pytest.warns(RuntimeWarning, match="p0.*no valid pixel"):
        s = ds[0]
    assert s["meta"]["id"] == "p1" and int(s["valid"].sum()) == int((img > 100).sum())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ds[0]["meta"]["id"] == "p1"  # remembered: no second read, no second warning
    only_empty = rsadapt.load_dataset(f"folder:{tmp_path}?nodata=-999").subset([0])
    with pytest.warns(RuntimeWarning), pytest.raises(RsadaptError, match="entirely nodata"):
        only_empty[0]


def test_common_options_gt_limit_crop(tmp_path):
    img = np.arange(1, 65, dtype=np.uint8).reshape(8, 8).repeat(4, 0).repeat(4, 1)
    disp = np.linspace(-3, 3, 32 * 32, dtype=np.float32).reshape(32, 32)
    disp[10:20, 5:9] = -999
    for i in range(3):
        _write_pair(tmp_path, f"p{i}", img, img, disp)
    ds = rsadapt.load_dataset(f"folder:{tmp_path}?nodata=-999&limit=2&crop=16x12")
    assert len(ds) == 2
    s = ds[0]
    assert s["left"].shape == (1, 16, 12)
    np.testing.assert_array_equal(np.isnan(s["disp"][0].numpy()), disp[8:24, 10:22] == -999)
    np.testing.assert_array_equal(s["valid"][0].numpy(), disp[8:24, 10:22] != -999)
    unsup = rsadapt.load_dataset(f"folder:{tmp_path}", gt=0)
    assert not unsup.has_disparity and "disp" not in unsup[0] and bool(unsup[0]["valid"].all())
