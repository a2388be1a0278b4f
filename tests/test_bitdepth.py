"""Serving a zoo model to images of another band count or bit depth (issue 22: GF-7 through 3-band models)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rsadapt import zoo
from rsadapt.adapter.bitdepth import BitDepthStretch, card_for_target
from rsadapt.card import ModelCard
from rsadapt.errors import RsadaptError
from rsadapt.io import write_tiff

TAG = "hmsmnet_lite.synth"


def _pair(seed: int = 0, size: int = 96, shift: int = 3):
    rng = np.random.default_rng(seed)
    base = rng.random((size // 4, size // 4 + 4))
    tex = np.kron(base, np.ones((4, 4)))[:, : size + 8] * 150 + 40 + rng.random((size, size + 8)) * 20
    left = tex[:, 8:].astype(np.float32)
    right = tex[:, 8 - shift: size + 8 - shift].astype(np.float32)  # right(x + shift) = left(x): d = -shift
    return left, right


def _dataset_mode_copy(tmp_path: Path) -> Path:
    """The zoo model with a fixed-statistics (8-bit) card, as the imported US3D models have."""
    dst = tmp_path / "fixed8"
    shutil.copytree(zoo.resolve(TAG), dst)
    card = json.loads((dst / "card.json").read_text())
    card["normalization"] = {"mode": "dataset", "mean": [120.0, 110.0, 100.0], "std": [46.0, 44.0, 42.0], "scale": None}
    card["bit_depth"] = 8
    (dst / "card.json").write_text(json.dumps(card))
    return dst


def test_one_band_refit_equals_the_three_band_model_on_a_grey_image():
    left, right = _pair()
    three = zoo.load_model(TAG).eval()
    one = zoo.load_model(TAG, in_chans=1).eval()
    assert one.in_chans == 1 and three.in_chans == 3
    assert (one.card.provenance or {})["band_refit"] == {"from": 3, "to": 1}
    l1, r1 = torch.from_numpy(left)[None, None], torch.from_numpy(right)[None, None]
    with torch.inference_mode():
        d1 = one(l1, r1).disparity
        d3 = three(l1.repeat(1, 3, 1, 1), r1.repeat(1, 3, 1, 1)).disparity
    # the summed first conv on one band is the 3-band conv on three copies of it
    assert float((d1 - d3).abs().max()) < 1e-3
    assert abs(float(d1[..., 16:-16, 16:-16].median()) + 3.0) < 1.0  # and it still finds the shift


def test_stretch_makes_a_fixed_statistics_model_serve_another_bit_depth(tmp_path):
    folder = _dataset_mode_copy(tmp_path)
    left, right = _pair(seed=1)
    l8 = torch.from_numpy(left)[None, None].repeat(1, 3, 1, 1)
    r8 = torch.from_numpy(right)[None, None].repeat(1, 3, 1, 1)
    l12, r12 = l8 * 9.0 + 300.0, r8 * 9.0 + 300.0  # the same scene as a 12-bit sensor records it
    plain = zoo.load_model(f"local-dir:{folder}").eval()
    served = zoo.load_model(f"local-dir:{folder}", bit_depth=12).eval()
    assert isinstance(served.normalizer, BitDepthStretch) and not isinstance(plain.normalizer, BitDepthStretch)
    with torch.inference_mode():
        ref = plain(l8, r8).disparity
        raw12 = plain(l12, r12).disparity
        fit12 = served(l12, r12).disparity
        stretched8 = zoo.load_model(f"local-dir:{folder}", bit_depth=16).eval()(l8, r8).disparity
    inner = (..., slice(16, -16), slice(16, -16))
    err_raw = float((raw12 - ref)[inner].abs().mean())
    # the stretch depends on percentiles only: any gain and offset of the sensor gives the same map
    assert float((fit12 - stretched8).abs().max()) < 1e-3
    assert abs(float(fit12[inner].median()) + 3.0) < 1.0
    assert err_raw > 1.0, err_raw  # fed raw, the 12-bit values saturate the 8-bit statistics


def test_card_for_target_rules():
    card = ModelCard.load(zoo.resolve(TAG) / "card.json")
    same, stretch = card_for_target(card, in_chans=3, bit_depth=16)
    assert same is card and not stretch  # image mode: a per-image z-score needs no stretch
    fixed = ModelCard.load(zoo.resolve(TAG) / "card.json")
    fixed.normalization.mode, fixed.normalization.mean, fixed.normalization.std = "dataset", [1.0, 2.0, 3.0], [2.0, 4.0, 6.0]
    fixed.bit_depth = 8
    one, stretch = card_for_target(fixed, in_chans=1, bit_depth=8)
    assert not stretch and one.in_chans == 1 and one.normalization.mean == [2.0] and one.normalization.std == [4.0]
    assert fixed.in_chans == 3  # the original card is not touched
    assert card_for_target(fixed, bit_depth=11)[1]
    with pytest.raises(RsadaptError, match="in_chans must be"):
        card_for_target(fixed, in_chans=0)


def test_recommend_ranks_three_band_models_on_one_band_uint16_pairs(tmp_path):
    from rsadapt.recommend.core import recommend_models

    for i in range(2):
        left, right = _pair(seed=10 + i, size=128)
        for view, img in (("left", left), ("right", right)):
            (tmp_path / view).mkdir(exist_ok=True)
            write_tiff(tmp_path / view / f"P{i}_{view}.tif", (img * 12).astype(np.uint16))
    report = recommend_models(f"folder:{tmp_path}", [TAG, "hmsmnet_lite.us3d"], max_pairs=2, crop=0, distance=False)
    rows = {r["name"]: r for r in report.rows}
    for tag in (TAG, "hmsmnet_lite.us3d"):
        assert "error" not in rows[tag], rows[tag]
        assert 0 <= rows[tag]["ce"] < 3.0


def test_gf7_pair_predicts_end_to_end_with_a_three_band_model_and_with_dsmnet_gf7(tmp_path, monkeypatch):
    """A real 1-band uint16 GaoFen-7 pair (crop) from the CLI: the shipped 3-band US3D model (input conv
    refitted) and the authors' GF-7 DSMNet (imported from ../shared) agree on the scene's disparity."""
    import tifffile

    from conftest import SHARED, require
    from rsadapt.cli.main import main
    from rsadapt.io import read_disparity

    gf7 = SHARED / "data" / "whu-gf7-unlabelled"
    left_src = require(gf7 / "left" / "KM_226_left.tif")
    h5 = require(SHARED / "weights" / "gf7" / "DSMNetMIX.h5")
    monkeypatch.setenv(zoo.ZOO_PATH_ENV, str(tmp_path / "userzoo"))
    assert main(["zoo", "import", "dsmnet.gf7", "--src", str(h5)]) == 0
    crops = {}
    for view, src in (("left", left_src), ("right", gf7 / "right" / "KM_226_right.tif")):
        img = tifffile.imread(src)[384:640, 384:640]
        assert img.dtype == np.uint16 and img.ndim == 2
        crops[view] = tmp_path / f"{view}.tif"
        write_tiff(crops[view], img)
    maps = {}
    for tag in ("hmsmnet_lite.us3d", "dsmnet.gf7"):
        out = tmp_path / f"{tag}.tif"
        assert main(["predict", "--model", tag, "--left", str(crops["left"]), "--right", str(crops["right"]),
                     "--out", str(out), "--quiet"]) == 0
        maps[tag] = read_disparity(out)
        assert maps[tag].shape == (256, 256) and np.isfinite(maps[tag]).mean() > 0.99
    a, b = (m[32:-32, 32:-32] for m in maps.values())
    assert abs(float(np.median(a)) - float(np.median(b))) < 1.5
    assert float(np.median(np.abs(a - b))) < 1.5
