"""Tiled whole-scene prediction: no seams (tiled == whole within 0.05 px on a 2048² mosaic), georeference
kept, nodata propagated, right view, batch mode, one-line errors."""
from __future__ import annotations

import numpy as np
import pytest
import tifffile
import torch
import torch.nn.functional as F
from torch import nn

import rsadapt
from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.io import read_disparity, read_georef, write_tiff
from rsadapt.predict import TiledPredictor, blend_weights, predict_scene, tile_starts

from conftest import US3D

LOCAL_ARCH = "test_local_stereo"
GEOREF = {"ModelPixelScale": [0.3, 0.3, 0.0], "ModelTiepoint": [0.0, 0.0, 0.0, 500000.0, 3300000.0, 0.0]}


class LocalStereoNet(nn.Module):
    """A small real stereo network without any global operation: stride-2 features, a correlation cost
    volume over the half-resolution range, soft-argmin, bilinear upsampling. Divisor 2."""

    def __init__(self, disp_range=(-8, 8), in_chans: int = 3) -> None:
        super().__init__()
        self.disp_range = tuple(disp_range)
        self.in_chans = in_chans
        self.capabilities = rsadapt.Capabilities(signed_range=True, divisor=2)
        self.features = nn.Sequential(nn.Conv2d(in_chans, 8, 3, padding=1), nn.LeakyReLU(0.1),
                                      nn.Conv2d(8, 8, 3, stride=2, padding=1), nn.LeakyReLU(0.1),
                                      nn.Conv2d(8, 8, 3, padding=1))
        self.refine = nn.Conv2d(1 + in_chans, 1, 3, padding=1)

    def forward(self, left, right):
        fl, fr = self.features(left), self.features(right)
        dmin, dmax = self.disp_range[0] // 2, self.disp_range[1] // 2
        costs = []
        for d in range(dmin, dmax):  # left x matches right x − d
            shifted = torch.roll(fr, shifts=d, dims=-1)
            if d > 0:
                shifted[..., :d] = 0
            elif d < 0:
                shifted[..., d:] = 0
            costs.append((fl * shifted).mean(1, keepdim=True))
        prob = torch.softmax(torch.cat(costs, 1) * 4.0, dim=1)
        cand = torch.arange(dmin, dmax, dtype=left.dtype, device=left.device).view(1, -1, 1, 1) * 2.0
        coarse = (prob * cand).sum(1, keepdim=True)
        disp = F.interpolate(coarse, size=left.shape[-2:], mode="bilinear", align_corners=False)
        disp = disp + 0.1 * torch.tanh(self.refine(torch.cat([disp, left], 1)))
        return rsadapt.StereoOutput(disparity=disp)


def _local_factory(disp_range=(-8, 8), in_chans=3, **kwargs):
    torch.manual_seed(0)  # every build has the same weights, so the CLI and the test see one model
    return LocalStereoNet(disp_range, in_chans)


class _LocalPlugin:
    @rsadapt.hookimpl
    def rsadapt_register_models(self, registry):
        registry.register(LOCAL_ARCH, _local_factory, capabilities=rsadapt.Capabilities(signed_range=True, divisor=2),
                          description="test-only local stereo net")


@pytest.fixture(scope="module")
def local_arch():
    from rsadapt.plugins import get_host

    if LOCAL_ARCH not in get_host().models:
        rsadapt.register_plugin(_LocalPlugin(), "test_local_stereo_plugin")
    return LOCAL_ARCH


def local_model(disp_range=(-8, 8), in_chans=3):
    net = rsadapt.create_model(LOCAL_ARCH, disp_range=disp_range, in_chans=in_chans)
    return rsadapt.adapt(net, disp_range=disp_range, normalization="image").eval()


def _textured_pair(h, w, shift=3, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w + 16, 3)).astype(np.float32), (0, 0), 1.2)
    base = (base - base.min()) / (base.max() - base.min()) * 240 + 10
    return base[:, 8:8 + w].astype(np.uint8), base[:, 8 + shift:8 + shift + w].astype(np.uint8)


def _mosaic_pair(size: int):
    """A size² mosaic of the shared US3D pairs (real imagery), else a synthetic textured pair."""
    if size == 2048 and US3D.exists():
        import tifffile as tf

        lefts = [tf.imread(p) for p in sorted((US3D / "left").glob("*.tif"))[:4]]
        rights = [tf.imread(p) for p in sorted((US3D / "right").glob("*.tif"))[:4]]
        if len(lefts) == 4 and all(a.shape[:2] == (1024, 1024) for a in lefts + rights):
            row = lambda imgs: np.concatenate([np.concatenate(imgs[:2], 1), np.concatenate(imgs[2:], 1)], 0)  # noqa: E731
            return row(lefts), row(rights)
    return _textured_pair(size, size)


def _whole(model, left, right, view="left"):
    lt = torch.from_numpy(left.transpose(2, 0, 1).astype(np.float32))[None]
    rt = torch.from_numpy(right.transpose(2, 0, 1).astype(np.float32))[None]
    with torch.inference_mode():
        out = model(lt, rt) if view == "left" else model.predict_right(lt, rt)
    return out.disparity[0, 0].numpy()


# -- geometry -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("size,tile,overlap,align", [(2048, 512, 128, 16), (1000, 256, 64, 16), (300, 512, 64, 1),
                                                     (777, 200, 50, 4)])
def test_tile_starts_cover_overlap_and_align(size, tile, overlap, align):
    windows = tile_starts(size, tile, overlap, align)
    assert windows[0][0] == 0 and windows[-1][1] == size
    for (a0, a1), (b0, _) in zip(windows, windows[1:]):
        assert b0 % align == 0 and a1 - b0 >= overlap and b0 > a0
    covered = np.zeros(size, bool)
    for a, b in windows:
        covered[a:b] = True
        assert b - a <= max(tile + align - 1, size if size <= tile else 0)
    assert covered.all()


@pytest.mark.parametrize("ramp", ["linear", "cosine"])
def test_blend_weights_of_two_neighbours_sum_to_one_and_ignore_borders(ramp):
    tile, overlap = 256, 128
    a = blend_weights(tile, tile, overlap, top=False, bottom=False, left=False, right=True, ramp=ramp)[0]
    b = blend_weights(tile, tile, overlap, top=False, bottom=False, left=True, right=False, ramp=ramp)[0]
    total = np.zeros(tile + tile - overlap)
    total[:tile] += a
    total[tile - overlap:] += b
    np.testing.assert_allclose(total, 1.0, atol=1e-6)
    assert a[-40:].max() == 0.0 and b[:40].max() == 0.0  # the pixels that saw the tile border count for nothing
    assert a[0] == 1.0 and b[-1] == 1.0  # scene borders keep full weight


# -- the tiler against the whole image -------------------------------------------------------------------
@pytest.mark.parametrize("size", [512, pytest.param(2048, marks=pytest.mark.slow)])
def test_tiled_scene_equals_whole_image(tmp_path, local_arch, size):
    left, right = _mosaic_pair(size)
    left = left.copy()
    left[:37, :, :] = 0  # a nodata border
    write_tiff(tmp_path / "L.tif", left, georef=GEOREF)
    write_tiff(tmp_path / "R.tif", right, georef=GEOREF)
    tile = 512 if size == 2048 else 256
    right_view = size != 2048  # the right view (twice the work) is checked on the small mosaic
    rc = main(["predict", "--model", local_arch, "--disp-range", "-8", "8", "--normalization", "image",
               "--left", str(tmp_path / "L.tif"), "--right", str(tmp_path / "R.tif"), "--out", str(tmp_path / "D.tif"),
               "--tile", str(tile), "--overlap", "128", "--quiet"]
              + (["--right-out", str(tmp_path / "DR.tif")] if right_view else []))
    assert rc == 0
    model = local_model()
    whole = _whole(model, left, right)
    tiled = read_disparity(tmp_path / "D.tif")
    has_data = left.any(-1)
    assert np.isnan(tiled[~has_data]).all()  # nodata in → nodata out
    assert np.abs(tiled[has_data] - whole[has_data]).max() < 0.05
    assert np.abs(whole[has_data]).max() > 0.5  # the comparison is about real, varying disparities
    if right_view:
        whole_right = _whole(model, left, right, view="right")
        tiled_right = read_disparity(tmp_path / "DR.tif")
        right_has_data = right.any(-1)
        assert np.isnan(tiled_right[~right_has_data]).all()
        assert np.abs(tiled_right[right_has_data] - whole_right[right_has_data]).max() < 0.05
    assert read_georef(tmp_path / "D.tif")["ModelTiepoint"] == GEOREF["ModelTiepoint"]
    with tifffile.TiffFile(tmp_path / "D.tif") as tif:
        raw = tif.pages[0].asarray()
        assert tif.pages[0].dtype == np.float32 and float(tif.pages[0].tags[42113].value) == -999.0
    assert (raw[:37] == -999.0).all()


def test_tiling_seams_would_show_without_scene_normalisation(local_arch, monkeypatch):
    """Per-tile z-scores differ from the scene's: the tiler normalises tiles with the scene's statistics."""
    left, right = _textured_pair(256, 256)
    left = left.astype(np.float32)
    left[:, 128:] = left[:, 128:] * 0.4  # a strong brightness change between the two halves
    model = local_model()
    whole = _whole(model, left, right)
    tiler = TiledPredictor(model, tile=128, overlap=64, progress=False)
    tiled = tiler.predict_views(left, right.astype(np.float32))["left"]
    assert np.abs(tiled - whole).max() < 0.05
    import rsadapt.predict.tiling as predict_module

    monkeypatch.setattr(predict_module, "_uses_image_normalization", lambda model: False)  # per-tile z-scores
    per_tile = tiler.predict_views(left, right.astype(np.float32))["left"]
    assert np.abs(per_tile - whole).max() > 0.05


def test_constant_model_blends_to_the_constant(local_arch):
    class Constant(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.zeros(1))

        def forward(self, left, right):
            return rsadapt.StereoOutput(disparity=torch.full_like(left[:, :1], -2.5))

    left, right = _textured_pair(300, 333)
    d = TiledPredictor(Constant(), tile=96, overlap=32, progress=False).predict_views(left, right)["left"]
    np.testing.assert_allclose(d, -2.5, atol=1e-5)


def test_border_reach_sets_the_overlap(local_arch):
    from rsadapt.predict import DEFAULT_OVERLAP, border_reach, overlap_for_reach

    reach = border_reach(local_model(), size=128)
    assert 4 <= reach < DEFAULT_OVERLAP * 3 // 8  # the default overlap is enough for a compact network
    assert overlap_for_reach(reach, 2) * 3 // 8 >= reach and overlap_for_reach(0) == 0
    net = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=3)
    hmsm = rsadapt.adapt(net, disp_range=(-16, 16), normalization="image").eval()
    assert border_reach(hmsm, size=128) == 64  # its global (squeeze-excitation) fusion reaches everywhere


# -- batch and errors -----------------------------------------------------------------------------------
def test_batch_folder_writes_one_output_per_pair(tmp_path, local_arch):
    for i in range(2):
        left, right = _textured_pair(64, 96, seed=i)
        (tmp_path / "scenes" / "left").mkdir(parents=True, exist_ok=True)
        (tmp_path / "scenes" / "right").mkdir(parents=True, exist_ok=True)
        write_tiff(tmp_path / "scenes" / "left" / f"S{i}_LEFT_RGB.tif", left)
        write_tiff(tmp_path / "scenes" / "right" / f"S{i}_RIGHT_RGB.tif", right)
    rc = main(["predict", "--model", local_arch, "--disp-range", "-8", "8", "--normalization", "image",
               "--batch", str(tmp_path / "scenes"), "--out-dir", str(tmp_path / "out"), "--tile", "64",
               "--overlap", "auto", "--quiet"])  # overlap from the measured border reach
    assert rc == 0
    model = local_model()
    for i in range(2):
        left, right = _textured_pair(64, 96, seed=i)
        d = read_disparity(tmp_path / "out" / f"S{i}_LEFT_RGB_disp.tif")
        assert np.abs(d - _whole(model, left, right)).max() < 0.05


def test_size_mismatch_and_missing_model_are_one_line_errors(tmp_path, local_arch, capsys):
    left, right = _textured_pair(64, 64)
    write_tiff(tmp_path / "L.tif", left)
    write_tiff(tmp_path / "R.tif", right[:, :60])
    with pytest.raises(RsadaptError, match="60"):
        predict_scene(local_model(), tmp_path / "L.tif", tmp_path / "R.tif", tmp_path / "D.tif")
    rc = main(["predict", "--model", str(tmp_path / "no-such-model"), "--left", str(tmp_path / "L.tif"),
               "--right", str(tmp_path / "L.tif"), "--out", str(tmp_path / "D.tif")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "no-such-model" in err
    rc = main(["predict", "--model", local_arch, "--disp-range", "-8", "8", "--normalization", "image",
               "--left", str(tmp_path / "L.tif"), "--right", str(tmp_path / "L.tif"), "--out", str(tmp_path / "D.tif"),
               "--tile", "64", "--overlap", "64"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("rsadapt: error:") and "overlap" in err


# -- the outputs table ----------------------------------------------------------------------------------
def _occluded(rows):
    """1 where the left-right check finds the pixel occluded, else 0; 255 where the left image holds no data."""
    from rsadapt.predict.confidence import NODATA, OCCLUDED

    validity = rows.left_right()[0]
    return np.where(validity & NODATA, 255, (validity & OCCLUDED) > 0).astype(np.uint8)


@pytest.fixture
def occluded_output():
    from rsadapt.predict.outputs import LR_VIEWS, Output, register_output, unregister_output

    register_output(Output("occluded", _occluded, "also write the occlusion mask (uint8: 1 occluded, 255 nodata)",
                           dtype=np.uint8, nodata=255, views=LR_VIEWS, metavar="O.tif"))
    yield
    unregister_output("occluded")


def test_a_new_output_is_one_table_row_and_one_function(tmp_path, local_arch, occluded_output, capsys):
    """The output registered above: the CLI takes --occluded (a path for one scene, a flag with --out-dir)
    and one scene, a batch and one scene in bands of tile rows write it, with the same bits."""
    import json

    from rsadapt.predict.confidence import NODATA, OCCLUDED

    left, right = _textured_pair(100, 64, shift=4)  # two tile rows, so two bands
    left[:10, :12] = 0
    (tmp_path / "s").mkdir()
    write_tiff(tmp_path / "s" / "A_L.tif", left, georef=GEOREF)
    write_tiff(tmp_path / "s" / "A_R.tif", right, georef=GEOREF)
    (tmp_path / "list.txt").write_text("s/A_L.tif s/A_R.tif\n")
    model = ["predict", "--model", local_arch, "--disp-range", "-8", "8", "--normalization", "image", "--tile", "64",
             "--overlap", "32"]
    scene = ["--left", str(tmp_path / "s" / "A_L.tif"), "--right", str(tmp_path / "s" / "A_R.tif")]
    capsys.readouterr()
    assert main([*model, *scene, "--out", str(tmp_path / "d.tif"), "--validity", str(tmp_path / "v.tif"),
                 "--occluded", str(tmp_path / "o.tif")]) == 0
    assert json.loads(capsys.readouterr().out)["occluded"] == str(tmp_path / "o.tif")
    validity = tifffile.imread(tmp_path / "v.tif")
    with tifffile.TiffFile(tmp_path / "o.tif") as tif:
        occluded = tif.pages[0].asarray()
        assert tif.pages[0].tags[42113].value == "255"
    assert read_georef(tmp_path / "o.tif")["ModelTiepoint"] == GEOREF["ModelTiepoint"]
    np.testing.assert_array_equal(occluded, np.where(validity & NODATA, 255, (validity & OCCLUDED) > 0))
    assert {0, 1, 255} <= set(np.unique(occluded).tolist())
    assert main([*model, "--batch", str(tmp_path / "list.txt"), "--out-dir", str(tmp_path / "batch"), "--occluded",
                 "--quiet"]) == 0
    assert main([*model, *scene, "--out-dir", str(tmp_path / "bands"), "--occluded", "--quiet"]) == 0
    for folder in ("batch", "bands"):
        assert (tmp_path / folder / "A_L_occluded.tif").read_bytes() == (tmp_path / "o.tif").read_bytes(), folder
    capsys.readouterr()
    assert main([*model, *scene, "--out-dir", str(tmp_path / "bands"), "--occluded", "x.tif"]) == 2
    assert capsys.readouterr().err == ("rsadapt: error: with --out-dir, --occluded takes no path (it writes "
                                       "DIR/<stem>_occluded.tif), got x.tif\n")


def test_a_left_view_without_data_is_written_as_nodata(tmp_path, local_arch):
    """No tile holds data, so none is predicted: every output is nodata (this used to be a KeyError)."""
    _, right = _textured_pair(40, 48)
    write_tiff(tmp_path / "L.tif", np.zeros_like(right))
    write_tiff(tmp_path / "R.tif", right)
    predict_scene(local_model(), tmp_path / "L.tif", tmp_path / "R.tif", tmp_path / "D.tif",
                  validity_out=tmp_path / "V.tif", progress=False)
    assert (tifffile.imread(tmp_path / "D.tif") == -999.0).all() and (tifffile.imread(tmp_path / "V.tif") == 1).all()
