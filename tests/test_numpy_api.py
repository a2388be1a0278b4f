"""rsadapt.predict on numpy arrays; numpy images given to a model; create_model's random-weights warning."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt.errors import RsadaptError


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image").eval()


def _pair(dtype=np.uint8, shape=(40, 56, 3), scale=250):
    rng = np.random.default_rng(0)
    left = (rng.random(shape) * scale + 1).astype(dtype)
    return left, np.roll(left, -2, axis=1)


def test_predict_matches_the_model_on_tensors(model):
    left, right = _pair()
    d = rsadapt.predict(model, left, right)
    assert d.shape == (40, 56) and d.dtype == np.float32
    lt = torch.from_numpy(left.transpose(2, 0, 1).astype(np.float32))[None]
    rt = torch.from_numpy(right.transpose(2, 0, 1).astype(np.float32))[None]
    with torch.inference_mode():
        ref = model(lt, rt).disparity[0, 0].numpy()
    np.testing.assert_allclose(d, ref, atol=1e-3)  # float32 convolution order differs between calls
    assert model.training is False


@pytest.mark.parametrize("dtype,scale", [(np.uint16, 2000), (np.int32, 200), (np.float64, 1.0), (np.float16, 1.0)])
def test_any_dtype_and_grey_images(dtype, scale):
    torch.manual_seed(0)
    grey = rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image", in_chans=1).eval()
    left, right = _pair(dtype, (33, 47), scale)
    d = rsadapt.predict(grey, left, right)
    assert d.shape == (33, 47) and d.dtype == np.float32 and np.isfinite(d).all()
    np.testing.assert_allclose(d, rsadapt.predict(grey, left[..., None], right[..., None]), atol=1e-6)


def test_nodata_pixels_are_nan_and_training_state_is_kept(model):
    left, right = _pair()
    left[:5, :7] = 0  # all bands 0: no data
    model.train()
    try:
        d = rsadapt.predict(model, left, right, tta="vflip")
        assert model.training  # left as given
    finally:
        model.eval()
    assert np.isnan(d[:5, :7]).all() and np.isfinite(d[5:]).all()


def test_large_pairs_are_tiled(model):
    left, right = _pair(shape=(64, 96, 3))
    whole = rsadapt.predict(model, left, right)
    tiled = rsadapt.predict(model, left, right, tile=64, overlap=32, max_whole_pixels=1000)
    from rsadapt.predict import TiledPredictor

    assert tiled.shape == whole.shape and np.isfinite(tiled).all()
    ref = TiledPredictor(model, tile=64, overlap=32, progress=False).predict_views(
        left.astype(np.float32), right.astype(np.float32))["left"]
    np.testing.assert_allclose(tiled, ref, atol=1e-3)


def test_a_zoo_tag_is_loaded_and_verified():
    tag = rsadapt.list_models(pretrained=True)[0]
    left, right = _pair(shape=(32, 48, 3))
    d = rsadapt.predict(tag, left, right)
    assert d.shape == (32, 48) and np.isfinite(d).all()


@pytest.mark.parametrize("args,kwargs,match", [
    (("hmsmnet_tiny",), {}, r"'hmsmnet_tiny' is an architecture without weights"),
    (("nope",), {}, r"unknown model 'nope'"),
    ((42,), {}, r"model must be a zoo tag.*got int 42"),
    (("M", "left.tif"), {}, r"left image 'left.tif' is not a file \(no such file\)"),
    (("M", [[1, 2]]), {}, r"left must be a numpy array H×W or H×W×C, got list"),
    (("M", "TENSOR"), {}, r"got torch.Tensor.*\.cpu\(\)\.numpy\(\)"),
    (("M", "CHW"), {}, r"takes 3 band\(s\), the images have 56 \(shape \(3, 40, 56\); bands go last"),
    (("M", "SHORT"), {}, r"left and right differ in shape: \(40, 56, 3\) vs \(10, 56, 3\)"),
    (("M", "COMPLEX"), {}, r"left has dtype complex128"),
    (("M", "4D"), {}, r"left must be H×W or H×W×C \(bands last\), got shape \(1, 40, 56, 3\)"),
    (("M",), {"tta": "sharpen"}, r"tta='sharpen': unknown step\(s\) sharpen"),
    (("M",), {"tta": 3}, r"tta must be None.*got 3"),
    (("M",), {"nodata": "x"}, r"nodata must be a number, got 'x'"),
    (("M",), {"tile": 64, "overlap": 64}, r"tile=64, overlap=64: .*must be smaller"),
    (("NET",), {}, r"bare network.*rsadapt.adapt"),
])
def test_bad_inputs_are_one_line_errors(model, args, kwargs, match):
    left, right = _pair()
    values = {"M": model, "NET": model.network, "TENSOR": torch.zeros(3, 40, 56), "CHW": left.transpose(2, 0, 1),
              "SHORT": left, "COMPLEX": left.astype(complex), "4D": left[None]}
    call = [values.get(a, a) if isinstance(a, str) else a for a in args]
    if len(call) < 2:
        call.append(left)
    key = args[1] if len(args) > 1 and isinstance(args[1], str) else ""
    other = {"CHW": right.transpose(2, 0, 1), "SHORT": right[:10], "4D": right[None]}.get(key, right)
    with pytest.raises(RsadaptError, match=match) as info:
        rsadapt.predict(call[0], call[1], other, **kwargs)
    assert "\n" not in str(info.value)


def test_models_called_with_numpy_arrays_point_to_rsadapt_predict(model):
    left, right = _pair()
    for module in (model, model.network):  # the adapted model and the bare network create_model built
        with pytest.raises(RsadaptError, match=r"takes torch tensors B×C×H×W, got numpy.ndarray; .*rsadapt.predict"):
            module(left, right)
    with pytest.raises(RsadaptError, match="rsadapt.predict"):
        model.predict_right(left, right)


def test_create_model_of_a_zoo_tag_warns_once_about_random_weights():
    from rsadapt import api

    tag = rsadapt.list_models(pretrained=True)[0]
    api._warned_random.discard(tag)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rsadapt.create_model(tag)
        rsadapt.create_model(tag)
        rsadapt.create_model(tag, pretrained=True)
    texts = [str(w.message) for w in caught if "random weights" in str(w.message)]
    assert len(texts) == 1 and "pretrained=True" in texts[0] and tag in texts[0]
    with pytest.raises(RsadaptError, match="name must be an architecture.*got int 3"):
        rsadapt.create_model(3)


def test_the_readme_loads_zoo_models_with_pretrained_true():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert 'pretrained=True)' in text and "rsadapt.predict(" in text


def test_image_paths_are_read_with_their_nodata(model, tmp_path):
    from rsadapt.io import write_tiff

    left, right = _pair()
    left[:4, :6] = 7  # marked nodata by the file's GDAL_NODATA tag below
    write_tiff(tmp_path / "L.tif", left, nodata=7)
    write_tiff(tmp_path / "R.tif", right)
    from_files = rsadapt.predict(model, tmp_path / "L.tif", str(tmp_path / "R.tif"))
    from_arrays = rsadapt.predict(model, left, right, nodata=7)
    np.testing.assert_allclose(from_files, from_arrays, atol=1e-6, equal_nan=True)
    assert np.isnan(from_files[:4, :6]).all() and np.isfinite(from_files[4:]).all()
