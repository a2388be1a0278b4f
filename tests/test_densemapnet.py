"""DenseMapNet plugin: the authors' Keras weights (golden outputs, strict loading, refusal of another
network's file), the range mapping (a centred right-view shift), and the faithful width. The contracts
every network keeps are in test_models_registry."""
from __future__ import annotations

import pytest
import torch

import rsadapt
from conftest import REFERENCE, SHARED, require
from rsadapt.errors import RsadaptError

H5 = SHARED / "weights" / "us3d" / "DenseMapNet" / "DenseMapNet.h5"
OTHER_H5 = SHARED / "weights" / "us3d" / "StereoNet" / "StereoNet.h5"
MEAN_TOL, P99_TOL = 1e-3, 1e-2


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def golden() -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(require(REFERENCE / "golden_densemapnet.safetensors")))


def authors_net(disp_range=(-64, 64)):
    from rsadapt.nn.keras import keras_state_dict

    net = rsadapt.create_model("densemapnet", disp_range=disp_range).eval()
    net.load_state_dict(keras_state_dict(net, require(H5)), strict=True)
    return net


def assert_golden(got: torch.Tensor, want: torch.Tensor, what: str) -> None:
    assert got.shape == want.shape, what
    err = (got - want).abs().flatten()
    mean, p99 = float(err.mean()), float(err.quantile(0.99))
    assert mean <= MEAN_TOL and p99 <= P99_TOL, f"{what}: mean {mean:.2e} p99 {p99:.2e} max {float(err.max()):.2e}"


def test_faithful_parameter_count():
    n = sum(p.numel() for p in rsadapt.create_model("densemapnet").parameters())
    assert n == 290_290  # every weight of their .h5 (0.29 M)


def test_golden_through_keras_state_dict(golden):
    net = authors_net()
    left, right = (golden[k].float() / 127.5 - 1 for k in ("left_raw", "right_raw"))
    with torch.inference_mode():
        out = net(left, right)
    assert_golden(out.disparity, golden["out_disparity"], "out_disparity")
    assert_golden(out.multiscale[-1].disparity, golden["disparity"], "disparity")


def test_golden_through_rsadapt_convert(golden, tmp_path):
    from rsadapt.adapter import Stats
    from rsadapt.convert import convert_checkpoint

    stats = Stats(bands=3, mean=[127.5] * 3, std=[127.5] * 3, count=[1] * 3)  # their x / 127.5 − 1
    out = convert_checkpoint("densemapnet", require(H5), tmp_path / "densemapnet.us3d", disp_range=(-64, 64),
                             stats=stats, normalization="dataset")
    model = rsadapt.create_model(f"local-dir:{out}", pretrained=True).eval()
    assert model.disp_range == (-64, 64)
    with torch.inference_mode():
        disp = model(golden["left_raw"].float(), golden["right_raw"].float()).disparity
    assert_golden(disp, golden["out_disparity"], "converted out_disparity")


def test_another_networks_file_is_refused_in_one_line():
    from rsadapt.nn.keras import keras_state_dict

    net = rsadapt.create_model("densemapnet")
    with pytest.raises(RsadaptError) as info:
        keras_state_dict(net, require(OTHER_H5))
    message = str(info.value)
    assert "\n" not in message and "is it a DenseMapNet file" in message and "StereoNet.h5" in message
    tiny = rsadapt.create_model("densemapnet_tiny")  # the right layers, the wrong widths: a shape error
    with pytest.raises(RsadaptError, match=r"Keras weight .* but ") as info:
        keras_state_dict(tiny, require(H5))
    assert "\n" not in str(info.value)


@pytest.fixture(scope="module")
def texture(golden) -> torch.Tensor:
    """A 256-row band of the real US3D crop, normalised as their reader does."""
    return golden["left_raw"][..., 64:320, :].float() / 127.5 - 1


def shifted(texture: torch.Tensor, d: int, x0: int = 100, w: int = 256):
    """left(x) = T(x0 + x), right(x') = T(x0 + d + x'): disparity d everywhere (x' = x − d)."""
    return texture[..., x0:x0 + w], texture[..., x0 + d:x0 + d + w]


def test_real_weights_recover_constant_shifts_of_both_signs(texture):
    net = authors_net()
    for d in (-6, 7):
        with torch.inference_mode():
            disp = net(*shifted(texture, d)).disparity[..., 16:-16, 16:-16]
        assert float((disp - d).abs().mean()) < 1.0, d


def test_off_centre_range_is_mapped_onto_the_trained_one(texture):
    """The released weights regress small disparities only (|d| ≲ 20 px on US3D); a range centred on
    c shifts the right view by c, so a shift of 60 px is found within (0, 128) but not within (-64, 64)."""
    left, right = shifted(texture, 60)
    with torch.inference_mode():
        centred = authors_net((-64, 64))(left, right).disparity[..., 16:-16, 80:-16]
        mapped = authors_net((0, 128))(left, right).disparity[..., 16:-16, 80:-16]
    assert float((mapped - 60).abs().mean()) < 1.0
    assert float((centred - 60).abs().mean()) > 20.0


def test_range_centre_is_an_exact_right_view_shift():
    """The network is the same for every range (no range-dependent weight); a range centred on c equals
    the (-64, 64) one on the right view moved by c columns (band-mean fill) plus c."""
    from rsadapt.adapter import shift_columns

    torch.manual_seed(0)
    base = rsadapt.create_model("densemapnet_tiny", disp_range=(-64, 64)).eval()
    other = rsadapt.create_model("densemapnet_tiny", disp_range=(-10, 31)).eval()
    other.load_state_dict(base.state_dict(), strict=True)
    left, right = torch.randn(1, 3, 40, 72), torch.randn(1, 3, 40, 72)
    with torch.inference_mode():
        got = other(left, right).disparity
        want = base(left, shift_columns(right, -10)).disparity + 10
        unshifted = base(left, right).disparity
    assert other.centre == 10 and torch.allclose(got, want, atol=1e-5)
    assert float((got - unshifted).abs().mean()) > 1e-2


def test_odd_sizes_are_replicate_padded_to_eight_and_cropped():
    torch.manual_seed(1)
    net = rsadapt.create_model("densemapnet_tiny").eval()
    left, right = torch.randn(1, 3, 37, 53), torch.randn(1, 3, 37, 53)
    padded = [torch.nn.functional.pad(x, (0, 3, 0, 3), mode="replicate") for x in (left, right)]
    with torch.inference_mode():
        got = net(left, right).disparity
        want = net(*padded).disparity[..., :37, :53]
    assert got.shape == (1, 1, 37, 53) and torch.allclose(got, want, atol=1e-6)


def test_dropout_acts_in_training_only():
    torch.manual_seed(2)
    net = rsadapt.create_model("densemapnet_tiny")
    left, right = torch.randn(1, 3, 32, 32), torch.randn(1, 3, 32, 32)
    net.train()
    with torch.no_grad():
        a, b = net(left, right).disparity, net(left, right).disparity
    assert float((a - b).abs().max()) > 1e-4
    net.eval()
    with torch.inference_mode():
        assert torch.equal(net(left, right).disparity, net(left, right).disparity)


@pytest.mark.parametrize("pool, dilation, rows", [(8, 1, 64), (1, 2, 16), (1, 1, 24)])
def test_conv_over_row_bands_equals_the_whole_conv(pool, dilation, rows):
    """Bands of rows (the last one partial) with the conv's reach read from their neighbours and zero rows
    past the image give the whole-image Keras-'same' conv, its max-pool and a per-pixel map before it."""
    from rsadapt.nn.tf_ops import Conv2dSame
    from rsadapt_densemapnet.model import conv_rows

    torch.manual_seed(1)
    conv = Conv2dSame(3, 5, 5, dilation=dilation)
    x = torch.randn(2, 3, 88, 40)
    pre = lambda t: torch.relu(t * 1.5 - 0.2)  # noqa: E731 - a per-pixel map (BN + ReLU)
    with torch.no_grad():
        ref = conv(pre(x))
        if pool > 1:
            ref = torch.nn.functional.max_pool2d(ref, pool)
        got = conv_rows(x, conv, pool=pool, pre=pre, rows=rows)
    assert got.shape == ref.shape
    assert float((got - ref).abs().max()) < 1e-5
    with pytest.raises(ValueError, match="stride-1"):
        conv_rows(x, Conv2dSame(3, 5, 4), rows=rows)


def test_inference_path_equals_the_layer_by_layer_forward():
    """The inference forward (banded convs, one buffer for the concatenations, BN in place) predicts what
    the layers in turn predict, at a size that is not a multiple of the band height."""
    torch.manual_seed(2)
    net = rsadapt.create_model("densemapnet").eval()
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    left, right = torch.rand(1, 3, 100, 76) * 2 - 1, torch.rand(1, 3, 100, 76) * 2 - 1
    ref = net(left, right).disparity.detach()  # autograd on: the layers in turn
    with torch.inference_mode():
        got = net(left, right).disparity
    assert got.shape == ref.shape == (1, 1, 100, 76)
    assert float((got - ref).abs().max()) < 1e-4 * max(1.0, float(ref.abs().max()))
