"""The real-texture warping generator, the vertical-offset augmentation and the LOTO split."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import rsadapt
from rsadapt.data.realtex import fill_nearest, forward_warp, vertical_shift
from rsadapt.data.transforms import HorizontalFlipSwap
from rsadapt.errors import RsadaptError
from rsadapt.io import write_tiff

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "us3d-jax"


def _texture(h=48, w=160, c=3, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.uniform(0, 255, (h, w, c)).astype(np.float32), (0, 0), 1.2)


def _sample_right_at(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    h, w = disp.shape
    xs = (np.arange(w, dtype=np.float32)[None] - disp).astype(np.float32)
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    return np.stack([cv2.remap(np.ascontiguousarray(right[..., c]), xs, ys, cv2.INTER_LINEAR)
                     for c in range(right.shape[2])], -1)


@pytest.mark.parametrize("roof, blur, tol", [(9.0, 1.2, 1e-3), (9.5, 6.0, 1.0)])
def test_warping_back_with_the_ground_truth_reproduces_the_source_on_visible_pixels(roof, blur, tol):
    # whole-pixel shifts come back exactly; a sub-pixel one is resampled twice (linear), which only a
    # smooth texture survives within a grey level
    tex = cv2.GaussianBlur(_texture(), (0, 0), blur) * (3.0 if blur > 2 else 1.0)
    h, w = tex.shape[:2]
    disp = np.full((h, w), -4.0, np.float32)  # signed: background at -4, a roof at +9 / +9.5
    disp[10:30, 60:100] = roof
    out = forward_warp(tex, disp)
    back = _sample_right_at(out["right"], disp)
    visible = ~out["occlusion"]
    visible[:, :2], visible[:, -2:] = False, False
    # a sub-pixel back-warp interpolates two right columns: leave out the pixel next to a jump
    jump = np.zeros_like(visible)
    jump[:, 1:] |= np.abs(np.diff(disp, axis=1)) > 1
    jump[:, :-1] |= np.abs(np.diff(disp, axis=1)) > 1
    visible &= ~jump
    err = np.abs(back - tex).max(-1)
    assert visible.mean() > 0.8
    assert err[visible].max() < tol
    # the occluded pixels are where the back-warp does not reproduce the source
    assert np.median(err[out["occlusion"] & (np.arange(w)[None] > 10)]) > 5 * tol


def test_occlusion_follows_z_order_the_higher_surface_hides_the_lower():
    tex = _texture(8, 120)
    disp = np.zeros((8, 120), np.float32)
    disp[:, 50:70] = 12.0  # a building 12 px high: lands 12 px left in the right view
    out = forward_warp(tex, disp)
    occ = out["occlusion"][0]
    # ground pixels 50-12 .. 49 map onto right columns 38..49, where the roof (50..61 → 38..49) lands:
    # they are hidden, the roof is not
    assert occ[38:50].all() and not occ[50:70].any()
    assert not occ[20:38].any() and not occ[70:110].any()
    # the right view shows the roof there, and sees a wall (no left pixel) right of the roof
    assert np.allclose(out["disp_right"][0, 38:58], 12.0)
    assert np.allclose(out["right"][0, 38:58], tex[0, 50:70])
    assert out["wall"][0, 58:70].all() and not out["wall"][0, :57].any()
    # mirror consistency on visible pixels: d_l(x) = d_r(x − d_l(x))
    xs = np.arange(120)
    vis = ~occ & (xs - disp[0] >= 0)
    xr = (xs - disp[0]).astype(int)
    assert np.allclose(out["disp_right"][0, xr[vis]], disp[0, vis])


def test_fill_nearest_takes_the_closest_valid_value():
    d = np.array([[1.0, np.nan, np.nan, 5.0, np.nan]], np.float32)
    assert np.array_equal(fill_nearest(d), np.array([[1, 1, 5, 5, 5]], np.float32))


def test_vertical_shift_moves_content_down_by_dy_sub_pixel():
    img = np.zeros((20, 5, 1), np.float32)
    img[10] = 100.0
    down = vertical_shift(img, 1.0)
    assert down[11, 0, 0] == pytest.approx(100) and down[10, 0, 0] == pytest.approx(0)
    up = vertical_shift(img, -1.0)
    assert up[9, 0, 0] == pytest.approx(100)
    half = vertical_shift(img, 0.25)
    assert half[10, 0, 0] == pytest.approx(75) and half[11, 0, 0] == pytest.approx(25)


def _image_folder(tmp_path, n=2, size=(96, 200)):
    for i in range(n):
        tex = cv2.GaussianBlur(_texture(*size, seed=i), (0, 0), 2.5)
        tex = (tex - tex.min()) / (tex.max() - tex.min()) * 255
        write_tiff(tmp_path / f"scene{i}.tif", np.clip(tex, 0, 255).astype(np.uint8))
    return tmp_path


def test_realtex_dataset_pairs_are_exact_and_flip_keeps_signs(tmp_path):
    folder = _image_folder(tmp_path)
    ds = rsadapt.load_dataset(f"realtex:{folder}:6:3?size=64&max_disp=12&vshift=0&radiometry=0")
    assert len(ds) == 6 and ds.bands == 3
    s = ds[0]
    assert s["left"].shape == (3, 64, 64) and s["disp"].shape == (1, 64, 64)
    d = s["disp"][0].numpy()
    assert np.abs(d).max() <= 12 and np.isfinite(d).all() and d.std() > 0.1
    # deterministic in the seed
    assert torch.equal(ds[0]["right"], s["right"])
    # the right view is the left warped by the ground truth (no radiometry, no offset)
    left, right = s["left"].numpy().transpose(1, 2, 0), s["right"].numpy().transpose(1, 2, 0)
    ok = ~s["occlusion"][0].numpy()
    ok[:, :14], ok[:, -14:] = False, False
    err = np.abs(_sample_right_at(right, d) - left).max(-1)[ok].mean()
    wrong = np.abs(_sample_right_at(right, d + 2) - left).max(-1)[ok].mean()
    assert err < 1.5 and err < 0.15 * wrong, (err, wrong)
    # a horizontal flip with view swap keeps the convention: new left pixel x is at x − d' in new right
    flipped = HorizontalFlipSwap(p=1.0)(s)
    fl, fr = flipped["left"].numpy().transpose(1, 2, 0), flipped["right"].numpy().transpose(1, 2, 0)
    fd = flipped["disp"][0].numpy()
    assert np.array_equal(fd, s["disp_right"][0].numpy()[:, ::-1])
    ok = ~flipped["occlusion"][0].numpy()
    ok[:, :14], ok[:, -14:] = False, False
    err = np.abs(_sample_right_at(fr, fd) - fl).max(-1)[ok].mean()
    wrong = np.abs(_sample_right_at(fr, -fd) - fl).max(-1)[ok].mean()  # the opposite sign
    assert err < 1.5 and err < 0.15 * wrong, (err, wrong)


def test_realtex_vertical_offsets_are_drawn_sub_pixel_within_the_bound(tmp_path):
    folder = _image_folder(tmp_path, n=1)
    ds = rsadapt.load_dataset(f"realtex:{folder}:24:0?size=48&max_disp=8&vshift=1.5")
    shifts = np.array([ds[i]["meta"]["vshift"] for i in range(len(ds))])
    assert np.abs(shifts).max() <= 1.5 and (shifts > 0.2).any() and (shifts < -0.2).any()
    assert (np.abs(shifts - np.round(shifts)) > 0.05).any()  # sub-pixel


@pytest.mark.parametrize("option, message", [("field=lidar", "field="), ("vshift=9", "vshift"),
                                             ("real=2", "real"), ("size=8", "size")])
def test_realtex_bad_options_name_themselves(tmp_path, option, message):
    folder = _image_folder(tmp_path, n=1)
    with pytest.raises(RsadaptError, match=message):
        rsadapt.load_dataset(f"realtex:{folder}:4?{option}")


def test_realtex_takes_texture_from_several_folders_joined_by_plus(tmp_path):
    a = _image_folder(tmp_path / "a", n=2)
    b = tmp_path / "b"
    b.mkdir()
    write_tiff(b / "other.tif", np.clip(_texture(96, 200, seed=7), 0, 255).astype(np.uint8))
    ds = rsadapt.load_dataset(f"realtex:{a}+{b}:30:0?size=48&max_disp=8")
    assert ds.source_ids() == ["scene0", "scene1", "other"]
    used = {ds[i]["meta"]["id"].split("_")[1] for i in range(len(ds))}
    assert used == {"scene0", "scene1", "other"}  # every folder's images are drawn
    # one folder alone gives its own sources only
    assert len(rsadapt.load_dataset(f"realtex:{b}:4:0?size=48").source_ids()) == 1
    gray = tmp_path / "gray"
    gray.mkdir()
    write_tiff(gray / "one.tif", np.full((64, 64), 9, np.uint8))
    with pytest.raises(RsadaptError, match="band count"):
        rsadapt.load_dataset(f"realtex:{a}+{gray}:4:0?size=48")
    with pytest.raises(RsadaptError, match="does not exist"):
        rsadapt.load_dataset(f"realtex:{a}+{tmp_path / 'nope'}:4:0?size=48")


def test_realtex_field_gt_needs_ground_truth(tmp_path):
    folder = _image_folder(tmp_path, n=1)
    with pytest.raises(RsadaptError, match="field=gt needs"):
        rsadapt.load_dataset(f"realtex:{folder}:4?field=gt")


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/us3d-jax not present")
def test_exclude_removes_the_scored_tile_from_every_source():
    tiles = sorted(p.name[:-len("_LEFT_RGB.tif")] for p in SHARED.rglob("*_LEFT_RGB.tif"))
    ds = rsadapt.load_dataset(f"realtex:{SHARED}:40:0?size=128&real=0.5&exclude={tiles[1]}")
    assert ds.source_ids() == [t for t in tiles if t != tiles[1]]
    assert all(tiles[1] not in ds[i]["meta"]["id"] for i in range(len(ds)))
    fields = {ds[i]["meta"]["field"] for i in range(len(ds))}
    assert fields == {"synth", "gt", "real"}
    # a real crop carries the sparse LiDAR (nodata as NaN), a warped one a dense exact field
    real = next(ds[i] for i in range(len(ds)) if ds[i]["meta"]["field"] == "real")
    assert torch.equal(real["valid"], torch.isfinite(real["disp"])) and real["valid"].float().mean() >= 0.25
    warped = next(ds[i] for i in range(len(ds)) if ds[i]["meta"]["field"] != "real")
    assert warped["valid"].all() and torch.isfinite(warped["disp"]).all()


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/us3d-jax not present")
def test_no_stored_fold_model_was_trained_on_its_scored_tile():
    loto = ROOT / "benchmarks" / "loto"
    folds = sorted(loto.glob("*/*/zero_shot/card.json"))
    if not folds:
        pytest.skip("no stored fold models")
    for card_file in folds:
        tile = card_file.parent.parent.name
        card = json.loads(card_file.read_text())
        specs = card["training"]["data"] + [card["training"]["config"]["data"]["val"] or ""]
        for spec in specs:
            assert spec.startswith("realtex:") and f"exclude={tile}" in spec, (card_file, spec)
        timing = json.loads((card_file.parent / "timing.json").read_text())
        assert timing["excluded_tile"] == tile
        if "init_from" in timing:  # trained on from another fold model: the same tile's, itself checked here
            assert Path(timing["init_from"]).parent.name == tile, (card_file, timing["init_from"])
            assert timing["cpu_seconds"] > timing["prior_cpu_seconds"] > 0
    adapted = sorted(loto.glob("*/*/adapted/timing.json"))
    for t in adapted:
        assert json.loads(t.read_text())["adapted_on"] == t.parent.parent.name
