"""The synthetic satellite stereo generator: exact geometry, matchability, presets, determinism, export."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import rsadapt
from rsadapt.data.synth import REGIONS, Realism, generate_pair
from rsadapt.data.synth.export import write_us3d
from rsadapt.data.synth.scene import make_scene
from rsadapt.errors import RsadaptError


def warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    h, w = disp.shape
    xx, yy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    out = cv2.remap(right.astype(np.float32), xx - disp, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(right.shape)


@pytest.fixture(scope="module")
def pairs():
    return {r: generate_pair(r, "wv3", 160, 11, sensor_changes={"noise": 0.0}) for r in ("us-suburban", "cn-dense")}


@pytest.mark.parametrize("region", ["us-suburban", "cn-dense"])
def test_right_warped_by_left_disparity_reproduces_left(pairs, region):
    p = pairs[region]
    left = p.left.astype(np.float32)
    visible = ~p.occlusion
    assert 0.5 < visible.mean() < 0.999  # occlusions exist but do not dominate
    err_map = np.abs(warp_right_to_left(p.right, p.disp) - left).mean(-1)[visible]
    err = err_map.mean()
    gy, gx = np.gradient(left.mean(-1))
    gradient = np.hypot(gx, gy).mean()
    zero_err = np.abs(warp_right_to_left(p.right, np.zeros_like(p.disp)) - left).mean(-1)[visible].mean()
    off_by_two = np.abs(warp_right_to_left(p.right, p.disp + 2) - left).mean(-1)[visible].mean()
    # what is left is bilinear mixing at depth edges (a few % of pixels) and 8-bit quantisation
    assert err < 0.35 * gradient and np.median(err_map) < 0.1 * gradient, (err, gradient)
    assert err < 0.4 * off_by_two and err < 0.1 * zero_err, (err, off_by_two, zero_err)


def test_left_right_disparities_consistent_and_signed(pairs):
    for p in pairs.values():
        h, w = p.disp.shape
        ys, xs = np.nonzero(~p.occlusion)
        xr = xs - p.disp[ys, xs]
        x0 = np.clip(np.floor(xr).astype(int), 0, w - 2)
        t = np.clip(xr - x0, 0, 1)
        dr = (1 - t) * p.disp_right[ys, x0] + t * p.disp_right[ys, x0 + 1]
        diff = np.abs(p.disp[ys, xs] - dr)
        # a match that falls between two right pixels across a right-view depth edge (a slope seen
        # edge-on by the right camera) cannot be checked by interpolation; everything else must agree
        smooth = np.abs(p.disp_right[ys, x0 + 1] - p.disp_right[ys, x0]) < 0.5
        assert smooth.mean() > 0.9
        assert np.mean(diff[smooth] < 0.25) > 0.995 and np.median(diff) < 0.05
        # occluded pixels are exactly those whose match the right view does not see
        ys, xs = np.nonzero(p.occlusion & (np.arange(w)[None] - p.disp > 1) & (np.arange(w)[None] - p.disp < w - 2))
        xr = np.round(xs - p.disp[ys, xs]).astype(int)
        assert np.mean(np.abs(p.disp[ys, xs] - p.disp_right[ys, xr]) > 0.5) > 0.8
        # mid-height reference plane: both signs occur
        assert (p.disp < -0.5).mean() > 0.1 and (p.disp > 0.5).mean() > 0.1


def test_sgbm_matches_generated_pair_far_better_than_zero():
    p = generate_pair("us-suburban", "wv3", 192, 3)
    left, right = (cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in (p.left, p.right))
    dmin = int(np.floor(p.disp.min()))
    ndisp = int(np.ceil((p.disp.max() - dmin + 1) / 16)) * 16
    sgbm = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=ndisp, blockSize=5, P1=200, P2=800,
                                 uniquenessRatio=5, mode=cv2.STEREO_SGBM_MODE_HH)
    pred = sgbm.compute(left, right).astype(np.float32) / 16
    ok = pred >= dmin
    sgbm_epe = float(np.abs(pred - p.disp)[ok].mean())
    zero_epe = float(np.abs(p.disp)[ok].mean())
    print(f"SGBM EPE {sgbm_epe:.2f} px on {ok.mean():.0%} of pixels vs zero prediction {zero_epe:.2f} px")
    assert ok.mean() > 0.7 and sgbm_epe < 0.3 * zero_epe


def _scene_stats(region: str) -> dict:
    frac, heights, areas = [], [], []
    for seed in range(2):
        scene = make_scene(np.random.default_rng(seed), REGIONS[region], (256, 256), 0.5)
        ids, counts = np.unique(scene.building[scene.building > 0], return_counts=True)
        frac.append((scene.building > 0).mean())
        heights.extend((scene.dsm - scene.ground)[scene.building > 0].tolist())
        areas.extend((counts * 0.25).tolist())
    return {"frac": np.mean(frac), "height": np.median(heights) if heights else 0.0,
            "area": np.median(areas) if areas else 0.0}


def test_region_presets_differ_in_density_heights_and_texture():
    s = {r: _scene_stats(r) for r in REGIONS}
    assert s["rural"]["frac"] < 0.5 * s["us-suburban"]["frac"]
    assert s["cn-dense"]["frac"] > 1.2 * s["us-suburban"]["frac"]
    assert s["cn-dense"]["height"] > 3 * max(s["us-suburban"]["height"], s["industrial"]["height"])
    assert s["industrial"]["area"] > 4 * s["us-suburban"]["area"]

    def spectrum_shares(region):  # power below 0.03 and above 0.1 cycles/px, mean of two pairs
        shares = []
        for seed in range(2):
            g = generate_pair(region, "wv3", 128, seed, sensor_changes={"noise": 0.0}).left.mean(-1)
            power = np.abs(np.fft.fft2(g - g.mean())) ** 2
            f = np.hypot(*np.meshgrid(np.fft.fftfreq(128), np.fft.fftfreq(128)))
            shares.append((power[(f > 0) & (f < 0.03)].sum() / power.sum(), power[f > 0.1].sum() / power.sum()))
        return np.mean(shares, axis=0)

    suburban, industrial, rural = (spectrum_shares(r) for r in ("us-suburban", "industrial", "rural"))
    # small houses, trees and cars put energy at high frequency; big roofs and fields at low frequency
    assert suburban[0] < industrial[0] - 0.05 and suburban[0] < rural[0] - 0.05
    assert suburban[1] > 1.4 * rural[1]


def test_deterministic_per_seed_and_sensor_presets():
    a, b = generate_pair("rural", None, 64, 5), generate_pair("rural", None, 64, 5)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.disp, b.disp)
    c = generate_pair("rural", None, 64, 6)
    assert not np.array_equal(a.disp, c.disp)
    bands = {s: generate_pair("industrial", s, 64, 0).left for s in ("wv3", "gf7", "superview", "geoeye")}
    assert [bands[s].shape[2] for s in bands] == [3, 1, 3, 8]
    assert bands["wv3"].dtype == np.uint8 and bands["gf7"].dtype == np.uint16
    assert bands["superview"].max() <= 2047 < bands["gf7"].max()


def test_realism_breaks_consistency_but_not_geometry():
    base = generate_pair("us-suburban", "wv3", 96, 2, sensor_changes={"noise": 0.0})
    dated = generate_pair("us-suburban", "wv3", 96, 2, Realism(gain=0.3, season=True, cars=6.0),
                          sensor_changes={"noise": 0.0})
    assert np.array_equal(base.disp, dated.disp) and np.array_equal(base.left, dated.left)
    assert not np.array_equal(base.right, dated.right)
    err = lambda p: np.abs(warp_right_to_left(p.right, p.disp) - p.left).mean(-1)[~p.occlusion].mean()  # noqa: E731
    assert err(dated) > 2 * err(base)


def test_synth_spec_and_us3d_round_trip(tmp_path):
    ds = rsadapt.load_dataset("synth:us-suburban+wv3:3:5?size=64&noise=0")
    assert len(ds) == 3 and ds.bands == 3 and ds.has_disparity
    s = ds[1]
    ref = generate_pair("us-suburban", "wv3", 64, 6, sensor_changes={"noise": 0.0})
    assert torch.equal(s["left"], torch.from_numpy(ref.left).permute(2, 0, 1).float())
    assert s["meta"]["city"] == "us-suburban" and s["meta"]["sensor"] == "WorldView-3"
    assert s["occlusion"].dtype == torch.bool and s["disp_right"].shape == (1, 64, 64)
    msi = rsadapt.load_dataset("synth:rural+wv3:1:0?size=48&bands=msi")
    assert msi.bands == 8 and msi.bit_depth == 11 and msi[0]["left"].shape == (8, 48, 48)
    with pytest.raises(RsadaptError, match="gf7"):
        rsadapt.load_dataset("synth:rural+gf7?bands=msi")
    with pytest.raises(RsadaptError, match="downtown"):
        rsadapt.load_dataset("synth:downtown")
    with pytest.raises(RsadaptError, match="wobble"):
        rsadapt.load_dataset("synth:rural?wobble=1")

    write_us3d(tmp_path, region="cn-dense", sensor="wv3", n=2, size=64, seed=3)
    back = rsadapt.load_dataset(f"us3d:{tmp_path}")
    assert len(back) == 2 and back.domains() == [("cn-dense", "WorldView-3")] * 2
    gen = generate_pair("cn-dense", "wv3", 64, 4, msi=True)
    got = back[1]
    assert torch.equal(got["left"], torch.from_numpy(gen.left).permute(2, 0, 1).float())
    np.testing.assert_array_equal(got["disp"][0].numpy(), gen.disp)
    np.testing.assert_array_equal(got["disp_right"][0].numpy(), gen.disp_right)
    msi = rsadapt.load_dataset(f"us3d:{tmp_path}?bands=msi")
    assert msi.bands == 8 and msi.bit_depth == 11
    np.testing.assert_array_equal(msi[1]["left"].permute(1, 2, 0).numpy(), gen.msi_left.astype(np.float32))
    meta = json.loads((tmp_path / "rsadapt_metadata.json").read_text())
    assert meta["tiles"]["CND_WV3_000004"]["region"] == "cn-dense"


def test_comma_lists_draw_only_the_named_presets():
    import rsadapt

    ds = rsadapt.load_dataset("synth:us-suburban,rural+wv3,geoeye:12:3?size=48")
    cities = {ds[i]["meta"]["city"] for i in range(len(ds))}
    sensors = {ds[i]["meta"]["sensor"] for i in range(len(ds))}
    assert cities == {"us-suburban", "rural"}
    assert sensors == {"WorldView-3", "GeoEye-1"}
    with pytest.raises(rsadapt.RsadaptError, match="'downtown'"):
        rsadapt.load_dataset("synth:us-suburban,downtown:2")


def test_cache_returns_identical_independent_samples():
    import torch

    import rsadapt

    ds = rsadapt.load_dataset("synth:rural+wv3:2:5?size=48&cache=1")
    a = ds[1]
    a["left"] += 1000.0  # a transform writing in place must not corrupt the cache
    b, fresh = ds[1], rsadapt.load_dataset("synth:rural+wv3:2:5?size=48")[1]
    assert torch.equal(b["left"], fresh["left"]) and torch.equal(b["disp"], fresh["disp"], )
