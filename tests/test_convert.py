"""`rsadapt convert`: authors' checkpoints → adapted model directories, refusing unsafe pickles."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt.adapter import compute_stats
from rsadapt.cli.main import main
from rsadapt.convert import convert_checkpoint, read_checkpoint
from rsadapt.errors import RsadaptError

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
US3D = SHARED / "data" / "us3d-jax"


def need(arch):
    assert arch in rsadapt.list_models(), f"{arch} not registered"


def us3d_pair(h=64, w=128):
    if not US3D.is_dir():
        pytest.skip(f"shared US3D data not found at {US3D}")
    import tifffile

    read = lambda p: torch.from_numpy(tifffile.imread(p)[400:400 + h, 300:300 + w].astype(np.float32)).permute(2, 0, 1)  # noqa: E731
    tile = "JAX_072_011_022"
    return read(US3D / "left" / f"{tile}_LEFT_RGB.tif"), read(US3D / "right" / f"{tile}_RIGHT_RGB.tif")


def test_faithful_cfnet_authors_checkpoint_round_trip(tmp_path):
    need("cfnet")
    left, right = us3d_pair()
    stats = compute_stats([{"left": left, "right": right}], progress=False)
    stats.save(tmp_path / "stats.json")
    torch.manual_seed(0)
    net = rsadapt.create_model("cfnet", disp_range=(0, 192))
    # the authors' training script: DataParallel module saved under "model" with torch.save
    torch.save({"epoch": 10, "model": {f"module.{k}": v for k, v in net.state_dict().items()}}, tmp_path / "ck.ckpt")
    out = tmp_path / "cfnet.us3d"
    assert main(["convert", "cfnet", "--src", str(tmp_path / "ck.ckpt"), "--disp-range", "-64", "64",
                 "--stats", str(tmp_path / "stats.json"), "--tag", "us3d", "--out", str(out)]) == 0
    loaded = rsadapt.create_model(f"local-dir:{out}", pretrained=True).eval()
    assert loaded.card.name == "cfnet.us3d" and loaded.card.training.manner == "converted"
    assert loaded.disp_range == (-64, 64) and loaded.card.normalization.mean == pytest.approx(stats.mean)
    reference = rsadapt.adapt(net, disp_range=(-64, 64), stats=stats).eval()
    with torch.no_grad():
        expected = reference(left[None], right[None]).disparity
        got = loaded(left[None], right[None]).disparity
    assert torch.equal(expected, got)
    assert float(expected.min()) >= -64 and expected.std() > 0


def test_single_band_conversion_sums_first_conv(tmp_path):
    need("hmsmnet_tiny")
    torch.manual_seed(0)
    net = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=3).eval()
    torch.save({"state_dict": net.state_dict()}, tmp_path / "rgb.pth")
    out = convert_checkpoint("hmsmnet_tiny", tmp_path / "rgb.pth", tmp_path / "gray", disp_range=(-16, 16),
                             normalization="image", in_chans=1)
    gray_model = rsadapt.create_model(f"local-dir:{out}", pretrained=True).eval()
    rgb_model = rsadapt.adapt(net, normalization="image").eval()
    assert gray_model.in_chans == 1
    left, right = us3d_pair(64, 64)
    gl, gr = left.mean(0, keepdim=True), right.mean(0, keepdim=True)
    with torch.no_grad():  # a gray image repeated in 3 bands sees the same first-layer response
        a = gray_model(gl[None], gr[None]).disparity
        b = rgb_model(gl.expand(3, -1, -1)[None], gr.expand(3, -1, -1)[None]).disparity
    assert torch.allclose(a, b, atol=1e-3)  # float noise through ten residual blocks


class NeedsCode:
    def __init__(self):
        self.weights = torch.zeros(2)


class ConvMatcher(torch.nn.Module):
    """A tiny conv feature + correlation net with no band-adaptation hook of its own."""

    def __init__(self, disp_range, in_chans=3):
        super().__init__()
        self.disp_range, self.in_chans = tuple(disp_range), in_chans
        self.stem = torch.nn.Conv2d(in_chans, 4, 3, padding=1)
        self.head = torch.nn.Conv2d(4, 4, 3, padding=1)

    def forward(self, left, right):
        from rsadapt.adapter import shift_columns

        fl, fr = self.head(self.stem(left)), self.head(self.stem(right))
        cands = torch.arange(*self.disp_range, dtype=torch.float32).view(1, -1, 1, 1)
        corr = torch.stack([(fl * shift_columns(fr, -int(d))).mean(1) for d in cands.flatten()], 1)
        return rsadapt.StereoOutput((corr.softmax(1) * cands).sum(1, keepdim=True))


def test_generic_first_conv_refit_for_plugins_without_a_hook(tmp_path):
    from rsadapt.plugins import get_host

    if "testconv" not in get_host().models:
        get_host().models.register("testconv", lambda disp_range, in_chans, **kw: ConvMatcher(disp_range, in_chans),
                                   capabilities=rsadapt.Capabilities(signed_range=False), plugin="tests")
    torch.manual_seed(0)
    net = rsadapt.create_model("testconv", disp_range=(0, 8), in_chans=3)
    torch.save({"model": {f"module.{k}": v for k, v in net.state_dict().items()}}, tmp_path / "rgb.tar")
    out = convert_checkpoint("testconv", tmp_path / "rgb.tar", tmp_path / "g", disp_range=(-4, 4),
                             normalization="image", in_chans=1)
    model = rsadapt.create_model(f"local-dir:{out}", pretrained=True)
    assert "stem.weight" in model.card.source and model.card.range_strategy == "shift"
    assert torch.allclose(model.network.stem.weight, net.stem.weight.sum(1, keepdim=True))
    assert torch.equal(model.network.head.weight, net.head.weight)
    left, right = us3d_pair(32, 48)
    gl, gr = left.mean(0, keepdim=True)[None], right.mean(0, keepdim=True)[None]
    rgb = rsadapt.adapt(net, disp_range=(-4, 4), normalization="image")
    with torch.no_grad():
        assert torch.allclose(model(gl, gr).disparity, rgb(gl.expand(-1, 3, -1, -1), gr.expand(-1, 3, -1, -1)).disparity,
                              atol=1e-5)


def _register_testconv():
    from rsadapt.plugins import get_host

    if "testconv" not in get_host().models:
        get_host().models.register("testconv", lambda disp_range, in_chans, **kw: ConvMatcher(disp_range, in_chans),
                                   capabilities=rsadapt.Capabilities(signed_range=False), plugin="tests")


@pytest.mark.parametrize("key, shape, message", [
    # an inner layer that differs only in its input channels: never refitted as if it were the input conv
    ("head.weight", (4, 2, 3, 3), "head.weight (4, 2, 3, 3) vs model (4, 4, 3, 3)"),
    # the input conv itself, wrong in more than its band count
    ("stem.weight", (5, 3, 3, 3), "first conv stem.weight has shape (5, 3, 3, 3), the model's is (4, 1, 3, 3)"),
])
def test_only_the_first_conv_is_refitted(tmp_path, capsys, key, shape, message):
    _register_testconv()
    state = rsadapt.create_model("testconv", disp_range=(0, 8), in_chans=3).state_dict()
    state[key] = torch.ones(shape)
    torch.save({"model": state}, tmp_path / "bad.pth")
    code = main(["convert", "testconv", "--src", str(tmp_path / "bad.pth"), "--disp-range", "0", "8",
                 "--normalization", "image", "--in-chans", "1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert err.startswith("rsadapt: error:") and err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_declared_first_conv_is_the_refit_target():
    from rsadapt.nn.weights import input_conv_keys

    assert input_conv_keys(rsadapt.create_model("cfnet_tiny", disp_range=(0, 64))) == (
        "feature_extraction.firstconv.0.0.weight",)
    assert input_conv_keys(rsadapt.create_model("pasmnet_tiny", disp_range=(0, 64))) == ("hourglass.E0.body.0.0.weight",)
    _register_testconv()  # undeclared: the first ≥ 3-dim weight in the network's order
    assert input_conv_keys(rsadapt.create_model("testconv", disp_range=(0, 8), in_chans=3)) == ("stem.weight",)


def test_pickle_needing_code_is_refused(tmp_path):
    torch.save({"model": NeedsCode()}, tmp_path / "evil.pth")
    with pytest.raises(RsadaptError, match="refused: the checkpoint needs arbitrary code") as info:
        read_checkpoint(tmp_path / "evil.pth")
    assert "\n" not in str(info.value)
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(RsadaptError, match="junk.ckpt"):
        read_checkpoint(tmp_path / "junk.ckpt")


def test_mismatched_checkpoint_names_first_keys(tmp_path, capsys):
    need("hmsmnet_tiny")
    state = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)).state_dict()
    first = next(iter(state))
    state["extra.weight"] = torch.zeros(1)
    del state[first]
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in state.items()}, tmp_path / "bad.safetensors")
    code = main(["convert", "hmsmnet_tiny", "--src", str(tmp_path / "bad.safetensors"), "--disp-range", "-16", "16",
                 "--normalization", "image", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and f"missing (first: {first})" in err and "unexpected (first: extra.weight)" in err
    assert err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_non_finite_weights_are_refused_by_convert_save_and_load(tmp_path, capsys):
    """NaN/inf weights would predict nodata everywhere with exit 0: convert, save_pretrained and zoo
    loading refuse them, naming the tensor."""
    need("hmsmnet_tiny")
    from safetensors.torch import save_file

    from rsadapt import zoo

    state = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)).state_dict()
    key = next(k for k, v in state.items() if v.is_floating_point() and v.dim() == 4)
    state[key] = state[key].clone()
    state[key].view(-1)[:3] = float("nan")
    save_file({k: v.contiguous() for k, v in state.items()}, tmp_path / "nan.safetensors")
    code = main(["convert", "hmsmnet_tiny", "--src", str(tmp_path / "nan.safetensors"), "--disp-range", "-16", "16",
                 "--normalization", "image", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and f"tensor {key} " in err and "3 non-finite value(s)" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()

    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    good = zoo.save_pretrained(model, tmp_path / "good")
    with torch.no_grad():
        dict(model.network.named_parameters())[key].fill_(float("inf"))
    with pytest.raises(rsadapt.RsadaptError, match=f"tensor {key} .* non-finite"):
        zoo.save_pretrained(model, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    # a weights file edited after publishing (card hash updated to match) is refused at load
    bad_state = {k: v.contiguous() for k, v in state.items()}
    from safetensors.torch import save

    blob = save(bad_state, metadata={"format": "pt"})
    (good / "model.safetensors").write_bytes(blob)
    card = rsadapt.ModelCard.load(good / "card.json")
    import hashlib

    card.weights.sha256, card.weights.size = hashlib.sha256(blob).hexdigest(), len(blob)
    card.save(good / "card.json")
    with pytest.raises(rsadapt.RsadaptError, match=f"tensor {key} .* non-finite"):
        rsadapt.create_model(f"local-dir:{good}", pretrained=True)
