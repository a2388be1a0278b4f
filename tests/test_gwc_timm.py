"""gwc_timm plugin: positive-only range, built-in backbone, correlation volume, timm path."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import rsadapt
from rsadapt.errors import RsadaptError
from rsadapt_gwc_timm.blocks import groupwise_correlation_volume
from rsadapt_gwc_timm.model import gwc_timm_tiny, timm_available


@pytest.mark.parametrize("name", ["gwc_timm", "gwc_timm_lite", "gwc_timm_tiny"])
def test_negative_dmin_is_rejected_with_the_adapter_hint(name):
    with pytest.raises(RsadaptError, match=r"supports only \[0, maxdisp\); use rsadapt.adapt"):
        rsadapt.create_model(name, disp_range=(-8, 32))
    assert not rsadapt.model_entry(name).capabilities.signed_range


def test_range_rounded_up_to_quarter_pixels():
    assert gwc_timm_tiny(disp_range=(0, 30)).disp_range == (0, 32)
    assert gwc_timm_tiny(disp_range=(4, 30)).disp_range == (0, 32)  # positive-only: always from 0
    with pytest.raises(RsadaptError, match="dmin < dmax"):
        gwc_timm_tiny(disp_range=(0, 0))
    with pytest.raises(RsadaptError, match="unknown argument"):
        gwc_timm_tiny(grops=2)


def test_builtin_backbone_forward_backward_any_size():
    torch.manual_seed(0)
    model = rsadapt.create_model("gwc_timm_tiny", disp_range=(0, 24))
    assert model.backbone_name == "basic"
    left, right = torch.randn(2, 3, 50, 90), torch.randn(2, 3, 50, 90)
    out = model(left, right)
    assert out.disparity.shape == (2, 1, 50, 90)
    assert [p.name for p in out.multiscale] == ["stem", "hourglass"]
    sum(p.disparity.mean() for p in out.multiscale).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()
    with torch.inference_mode():
        pred = model(left, right)
    assert pred.multiscale == []
    # soft-argmin over candidates 0, 4, …, 20 (full-res px) stays inside them
    assert pred.disparity.min() >= 0 and pred.disparity.max() <= 20 + 1e-4


def test_correlation_volume_matches_its_definition():
    torch.manual_seed(0)
    left, right = torch.randn(1, 6, 3, 10), torch.randn(1, 6, 3, 10)
    vol = groupwise_correlation_volume(left, right, groups=2, num_disp=4)
    assert vol.shape == (1, 2, 4, 3, 10)
    for k in range(4):
        for x in range(10):
            for g in range(2):
                expected = (left[0, 3 * g:3 * g + 3, :, x] * right[0, 3 * g:3 * g + 3, :, x - k]).mean(0) \
                    if x - k >= 0 else torch.zeros(3)
                assert torch.allclose(vol[0, g, k, :, x], expected, atol=1e-6)


def test_rgb_weights_load_into_one_band_model():
    torch.manual_seed(0)
    rgb = gwc_timm_tiny(in_chans=3).eval()
    gray = gwc_timm_tiny(in_chans=1).eval()
    gray.load_state_dict(rgb.state_dict(), strict=True)
    left, right = torch.randn(1, 1, 32, 64), torch.randn(1, 1, 32, 64)
    with torch.inference_mode():
        a = rgb(left.expand(-1, 3, -1, -1), right.expand(-1, 3, -1, -1)).disparity
        b = gray(left, right).disparity
    assert torch.allclose(a, b, atol=1e-4)


def test_timm_backbone_missing_is_a_clear_error():
    if timm_available():
        pytest.skip("timm is installed: the error path does not apply")
    with pytest.raises(RsadaptError, match=r"needs timm \(pip install 'rsadapt\[timm\]'\)"):
        rsadapt.create_model("gwc_timm", backbone="resnet18")
    assert rsadapt.create_model("gwc_timm").backbone_name == "basic"


def test_timm_backbone_forward():
    pytest.importorskip("timm")
    model = rsadapt.create_model("gwc_timm", backbone="resnet18", pretrained_backbone=False, in_chans=1)
    assert model.timm_backbone
    out = model(torch.randn(1, 1, 64, 96), torch.randn(1, 1, 64, 96))
    assert out.disparity.shape == (1, 1, 64, 96) and torch.isfinite(out.disparity).all()


def test_learns_a_known_positive_shift_on_real_texture(us3d_dir):
    tifffile = pytest.importorskip("tifffile")
    tile = tifffile.imread(sorted((us3d_dir / "left").glob("*.tif"))[0]).astype(np.float32)

    def pair(y0, x0, d, h=64, w=128):
        left, right = tile[y0:y0 + h, x0:x0 + w], tile[y0:y0 + h, x0 - d:x0 - d + w]
        mean, std = left.mean((0, 1)), left.std((0, 1)) + 1e-6
        return [torch.from_numpy(((a - mean) / std).transpose(2, 0, 1).copy()) for a in (left, right)]

    shifts = [5, 13]  # two crops, two shifts: a constant output cannot pass
    pairs = [pair(300, 300, 5), pair(600, 500, 13)]
    left, right = torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])
    target = torch.tensor(shifts, dtype=torch.float32).view(2, 1, 1, 1)
    torch.manual_seed(0)
    model = gwc_timm_tiny(disp_range=(0, 32))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(120):
        out = model(left, right)
        loss = sum(wt * F.smooth_l1_loss(p.disparity, target.expand_as(p.disparity))
                   for wt, p in zip((0.5, 1.0), out.multiscale))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.inference_mode():
        err = (model(left, right).disparity - target)[..., 8:-8, 16:-16].abs()
    for i, d in enumerate(shifts):
        assert err[i].mean() < 1.5, (d, err[i].mean().item())


def test_the_card_records_the_resolved_backbone_and_rebuilds_the_same_network_elsewhere(tmp_path, monkeypatch):
    """gwc_timm's default backbone depends on whether timm imports: the card must pin the one used."""
    import rsadapt_gwc_timm.model as gm

    from rsadapt import zoo

    monkeypatch.setattr(gm, "timm_available", lambda: False)
    net = rsadapt.create_model("gwc_timm", disp_range=(0, 16))
    assert net.backbone_name == "basic" and net.arch_kwargs == {"backbone": "basic"}
    model = rsadapt.adapt(net, disp_range=(-8, 8), normalization="image")
    assert model.card.arch_kwargs == {"backbone": "basic"}
    rsadapt.save_pretrained(model, tmp_path / "gwc_timm.pinned")
    # "elsewhere": timm imports there, so a bare `gwc_timm` would pick resnet18
    monkeypatch.setattr(gm, "timm_available", lambda: True)
    real_build = gm.build_backbone
    monkeypatch.setattr(gm, "build_backbone", lambda name, *a: real_build("basic", *a)[:2] + (name != "basic",))
    assert rsadapt.create_model("gwc_timm", disp_range=(0, 16)).arch_kwargs == {"backbone": "resnet18"}
    loaded = zoo.load_model(f"local-dir:{tmp_path / 'gwc_timm.pinned'}", pretrained=True)
    assert loaded.network.backbone_name == "basic"
    # explicit choices (and the lite / tiny variants' fixed backbones) are recorded as given
    assert rsadapt.create_model("gwc_timm", backbone="basic").arch_kwargs == {"backbone": "basic"}
    assert rsadapt.create_model("gwc_timm_tiny").arch_kwargs == {}
