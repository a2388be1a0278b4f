"""The network toolkit plugins build on (rsadapt.nn, rsadapt.build, register_variants)."""
from __future__ import annotations

import pytest
import torch
from torch import nn

import rsadapt
from rsadapt.errors import RsadaptError
from rsadapt.nn import (InputConv, adapt_input_conv, crop_to, load_weights, pad_to_divisor, refit_input_convs,
                        unwrap_state_dict)
from rsadapt.plugins import get_host


def test_adapt_input_conv_keeps_lead_channels_and_refits_each_band_block():
    torch.manual_seed(0)
    weight = torch.randn(5, 1 + 3 * 3, 3, 3)  # [disparity | 3 image bands | 3 gx | 3 gy]
    gray = adapt_input_conv(weight, 1, lead=1, groups=3)
    assert gray.shape == (5, 4, 3, 3)
    assert torch.equal(gray[:, :1], weight[:, :1])
    for g in range(3):
        assert torch.allclose(gray[:, 1 + g], weight[:, 1 + 3 * g: 4 + 3 * g].sum(1))
    six = adapt_input_conv(weight, 6, lead=1, groups=3)
    assert six.shape == (5, 1 + 18, 3, 3)
    # equal bands give the response of equal RGB bands: block sums are kept
    for g in range(3):
        assert torch.allclose(six[:, 1 + 6 * g: 7 + 6 * g].sum(1), weight[:, 1 + 3 * g: 4 + 3 * g].sum(1), atol=1e-5)
    assert adapt_input_conv(weight, 3, lead=1, groups=3) is weight


def test_refit_names_an_input_conv_that_differs_in_more_than_its_bands():
    state = {"stem.weight": torch.ones(4, 3, 3, 3), "head.weight": torch.ones(2, 4, 1, 1)}
    expected = {"stem.weight": torch.zeros(4, 1, 3, 3), "head.weight": torch.zeros(2, 8, 1, 1)}
    assert refit_input_convs(dict(state), expected, ["stem.weight"]) == "stem.weight"
    with pytest.raises(RsadaptError, match=r"ckpt: first conv stem.weight has shape \(4, 3, 3, 3\), the model's is "
                                           r"\(4, 1, 5, 5\)"):
        refit_input_convs(dict(state), {"stem.weight": torch.zeros(4, 1, 5, 5)}, ["stem.weight"], "ckpt")
    kept = dict(state)
    refit_input_convs(kept, expected, [InputConv("stem.weight")])
    assert kept["head.weight"].shape == (2, 4, 1, 1)  # never an inner layer


def test_unwrap_state_dict_undoes_wrappers_and_dataparallel_prefixes():
    sd = {"module.a": torch.zeros(1), "module.b": torch.ones(2)}
    assert set(unwrap_state_dict({"state_dict": sd, "epoch": 3}, "x")) == {"a", "b"}
    with pytest.raises(RsadaptError, match="x: no state_dict found"):
        unwrap_state_dict([], "x")
    with pytest.raises(RsadaptError, match="x: the checkpoint holds no tensors"):
        unwrap_state_dict({"model": {"lr": 0.1}}, "x")


def test_pad_to_divisor_and_crop_back():
    left, right = torch.arange(2 * 5 * 7.0).view(1, 2, 5, 7), torch.zeros(1, 2, 5, 7)
    pl, pr = pad_to_divisor(left, right, 4)
    assert pl.shape == pr.shape == (1, 2, 8, 8)
    assert torch.equal(pl[..., :5, :7], left) and torch.equal(pl[..., 7, :7], left[..., 4, :])  # replicate
    assert crop_to(pl, 5, 7).shape[-2:] == (5, 7) and crop_to(pl[..., ::4, ::4], 5, 7, 4).shape[-2:] == (2, 2)
    same = pad_to_divisor(pl, pr, 4)
    assert same[0] is pl


class _Matcher(nn.Module):
    def __init__(self, disp_range, in_chans, width: int = 4):
        super().__init__()
        self.disp_range, self.in_chans = disp_range, in_chans
        self.stem = nn.Conv2d(in_chans, width, 3, padding=1)
        self.head = nn.Conv2d(width, 1, 1)

    def forward(self, left, right):
        d = self.head(self.stem(left) - self.stem(right))
        return rsadapt.StereoOutput(d)


@pytest.fixture()
def variants():
    host = get_host()
    host.models.register_variants(_Matcher, {"tkmatch": ("toolkit test net", {}),
                                             "tkmatch_tiny": ("toolkit test net, tiny", {"width": 2})},
                                  capabilities=rsadapt.Capabilities(first_conv="stem.weight"), plugin="tests-toolkit")
    yield
    host.models.remove_plugin("tests-toolkit")


def test_variants_are_default_kwargs_and_cards_record_only_the_callers_options(variants):
    entries = [rsadapt.model_entry(n) for n in ("tkmatch", "tkmatch_tiny")]
    assert [e.family for e in entries] == ["tkmatch", "tkmatch"]
    assert entries[1].default_kwargs == {"width": 2} and entries[1].description == "toolkit test net, tiny"
    tiny = rsadapt.create_model("tkmatch_tiny", disp_range=(-4, 4))
    assert tiny.stem.out_channels == 2 and tiny.arch_kwargs == {}
    wide = rsadapt.create_model("tkmatch_tiny", disp_range=(-4, 4), width=6)
    assert wide.stem.out_channels == 6 and wide.arch_kwargs == {"width": 6}
    card = rsadapt.adapt(tiny, disp_range=(-4, 4), normalization="image").card
    assert card.arch == "tkmatch_tiny" and card.arch_kwargs == {}


def test_the_builder_checks_options_inputs_and_refits_bands_on_load(variants):
    with pytest.raises(RsadaptError, match="tkmatch: unknown argument.s. depth; known: width"):
        rsadapt.create_model("tkmatch", depth=3)
    net = rsadapt.create_model("tkmatch", disp_range=(-4, 4), in_chans=2)
    with pytest.raises(RsadaptError, match=r"tkmatch: built for in_chans=2, got 3 bands"):
        net(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8))
    with pytest.raises(RsadaptError, match="tkmatch: left and right must be B×C×H×W of one shape"):
        net(torch.zeros(1, 2, 8, 8), torch.zeros(1, 2, 8, 9))
    rgb = rsadapt.create_model("tkmatch", disp_range=(-4, 4), in_chans=3)
    gray = rsadapt.create_model("tkmatch", disp_range=(-4, 4), in_chans=1)
    gray.load_state_dict(rgb.state_dict())  # the declared first conv is refitted on load
    assert torch.allclose(gray.stem.weight, rgb.stem.weight.sum(1, keepdim=True))
    bad = {**rgb.state_dict(), "head.weight": torch.zeros(1, 3, 1, 1)}
    with pytest.raises(RsadaptError, match=r"w.pth: weights do not fit _Matcher: 1 mis-shaped \(first: head.weight"):
        load_weights(gray, {"model": bad}, "w.pth")


@pytest.mark.parametrize("padding,layout", [((1, 1, 1), torch.channels_last_3d), ((0, 1, 1), torch.contiguous_format),
                                            ((1, 0, 2), torch.channels_last_3d)])
def test_single_output_conv3d_is_conv3d_to_one_channel(padding, layout):
    """Per-plane 2D taps summed along the candidate axis give F.conv3d's one-channel output, its
    depth included when the depth padding is 0, for either memory layout, batch > 1, with a bias."""
    from rsadapt.nn import single_output_conv3d

    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 5, 6, 9, 11, generator=g).contiguous(memory_format=layout)
    weight, bias = torch.randn(1, 5, 3, 3, 3, generator=g), torch.randn(1, generator=g)
    with torch.inference_mode():
        got = single_output_conv3d(x, weight, bias, padding)
    want = torch.nn.functional.conv3d(x, weight, bias, 1, padding)
    assert got.shape == want.shape and torch.allclose(got, want, atol=1e-5)
    assert float(want.abs().mean()) > 0.5


def test_single_output_conv3d_refuses_what_it_does_not_compute():
    from rsadapt.nn import single_output_conv3d

    x = torch.zeros(1, 4, 3, 5, 5)
    for weight, padding, words in ((torch.zeros(2, 4, 3, 3, 3), (1, 1, 1), "1×C×kD×kH×kW"),
                                   (torch.zeros(1, 3, 3, 3, 3), (1, 1, 1), "(1, 3, 3, 3, 3)"),
                                   (torch.zeros(1, 4, 3, 3, 3), (1, 1), "three ints")):
        with pytest.raises(ValueError) as err:
            single_output_conv3d(x, weight, None, padding)
        assert words in str(err.value) and "\n" not in str(err.value)
