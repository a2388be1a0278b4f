"""Transforms keep geometry and nodata true."""
from __future__ import annotations

import pytest
import torch

import rsadapt
from rsadapt.data.transforms import (CenterCrop, Compose, HorizontalFlipSwap, PhotometricJitter, RandomCrop,
                                     SelectBands)
from rsadapt.errors import RsadaptError


def warp_error(sample: dict) -> float:
    """Mean |left − right sampled at x − d| over the non-occluded pixels (bilinear, torch)."""
    left, right, disp = sample["left"][None], sample["right"][None], sample["disp"][None]
    _, _, h, w = left.shape
    xs = torch.arange(w, dtype=torch.float32).view(1, 1, w).expand(1, h, w) - disp[:, 0]
    ys = torch.arange(h, dtype=torch.float32).view(1, h, 1).expand(1, h, w)
    grid = torch.stack([2 * xs / (w - 1) - 1, 2 * ys / (h - 1) - 1], -1)
    warped = torch.nn.functional.grid_sample(right, grid, align_corners=True, padding_mode="border")
    keep = ~sample["occlusion"][0]
    return float((warped - left).abs().mean(1)[0][keep].mean())


@pytest.fixture(scope="module")
def synth_sample():
    return rsadapt.load_dataset("synth:cn-dense+superview:1:4?size=96&noise=0")[0]


def test_flip_swap_keeps_geometry(synth_sample):
    s = synth_sample
    flipped = HorizontalFlipSwap(p=1.0)(s)
    assert torch.equal(flipped["left"], torch.flip(s["right"], (-1,)))
    assert torch.equal(flipped["disp"], torch.flip(s["disp_right"], (-1,)))
    assert torch.equal(flipped["occlusion"], torch.flip(s["occlusion_right"], (-1,)))
    before, after = warp_error(s), warp_error(flipped)
    negated = dict(flipped, disp=-flipped["disp"])  # the naive "negate" convention must be worse
    assert after < 1.5 * before + 1.0 and warp_error(negated) > 3 * after, (before, after, warp_error(negated))
    twice = HorizontalFlipSwap(p=1.0)(flipped)
    for key in ("left", "right", "disp", "disp_right", "valid", "occlusion"):
        assert torch.equal(twice[key], s[key])


def test_flip_without_right_disparity_is_left_alone_and_p_zero_is_identity(synth_sample):
    s = {k: v for k, v in synth_sample.items() if k != "disp_right"}
    assert HorizontalFlipSwap(p=1.0)(s) is s
    assert HorizontalFlipSwap(p=0.0)(synth_sample) is synth_sample
    unsup = {"left": synth_sample["left"], "right": synth_sample["right"], "valid": synth_sample["valid"]}
    out = HorizontalFlipSwap(p=1.0)(unsup)
    assert torch.equal(out["left"], torch.flip(unsup["right"], (-1,))) and out["valid"].shape == (1, 96, 96)


def _nan_sample():
    disp = torch.arange(40 * 50, dtype=torch.float32).view(1, 40, 50) / 100 - 5
    disp[0, 10:25, 7:30] = float("nan")
    img = torch.rand(3, 40, 50) * 255
    return {"left": img, "right": img.roll(1, -1), "disp": disp, "valid": torch.isfinite(disp),
            "meta": {"id": "x", "bit_depth": 8}}


def test_random_crop_keeps_nan_and_is_seeded():
    s = _nan_sample()
    a, b = RandomCrop(16, 24, generator=3)(s), RandomCrop(16, 24, generator=3)(s)
    assert torch.equal(a["left"], b["left"]) and a["disp"].shape == (1, 16, 24)
    # locate the window: the disparity ramp is unique, so its first value gives the offset
    first = int(round((float(a["disp"][0, 0, 0]) + 5) * 100)) if torch.isfinite(a["disp"][0, 0, 0]) else None
    crops = [RandomCrop(16, 24, generator=g)(s) for g in range(20)]
    assert len({float(c["left"][0, 0, 0]) for c in crops}) > 5  # different windows
    for c in crops:
        assert torch.equal(c["valid"], torch.isfinite(c["disp"]))
    assert any(bool((~c["valid"]).any()) for c in crops)
    top, left = divmod(first, 50) if first is not None else (None, None)
    if first is not None:
        assert torch.equal(a["left"], s["left"][:, top:top + 16, left:left + 24])
    assert CenterCrop(100)(s)["left"].shape == (3, 40, 50)  # smaller images are kept whole


def test_photometric_jitter_is_bit_depth_aware_and_per_view():
    img = torch.full((3, 8, 8), 1000.0)
    img[:, 0, 0] = 0  # fill pixel
    s = {"left": img, "right": img.clone(), "meta": {"bit_depth": 11}}
    out = PhotometricJitter(0.2, 0.2, 0.3, generator=1)(s)
    assert float(out["left"].max()) <= 2047 and float(out["left"][0, 0, 0]) == 0
    assert not torch.equal(out["left"], out["right"])
    again = PhotometricJitter(0.2, 0.2, 0.3, generator=1)(s)
    assert torch.equal(out["left"], again["left"])
    rel8 = PhotometricJitter(0.2, 0.2, 0.3, generator=1)({"left": img / 2047 * 255, "right": img / 2047 * 255,
                                                           "meta": {"bit_depth": 8}})["left"]
    torch.testing.assert_close(rel8 / 255, out["left"] / 2047)


def test_select_bands_and_compose_and_dataset_view(synth_sample):
    out = SelectBands([2, 0])(synth_sample)
    assert torch.equal(out["left"][1], synth_sample["left"][0]) and out["meta"]["bands"] == 2
    with pytest.raises(RsadaptError, match="cannot select"):
        SelectBands([5])(synth_sample)
    ds = rsadapt.load_dataset("synth:rural+gf7:2:0?size=64").with_transform(
        Compose([RandomCrop(32, generator=0), HorizontalFlipSwap(p=1.0, generator=0)]))
    s = ds[0]
    assert s["left"].shape == (1, 32, 32) and torch.equal(s["valid"], torch.isfinite(s["disp"]))
