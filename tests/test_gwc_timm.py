"""gwc_timm plugin: positive-only range, built-in backbone, correlation volume, timm path (the contracts every
network keeps are in test_models_registry).

The timm tests skip where timm does not import (the CPU torch of ``make test`` has no matching
torchvision); ``make test-timm`` runs this file in a second venv with CUDA torch + torchvision + timm,
sets ``RSADAPT_REQUIRE_TIMM=1`` (a missing timm then fails instead of skipping) and
``RSADAPT_OTHER_PYTHON`` (the main venv's python, without timm) for the cross-venv card tests.
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import rsadapt
from rsadapt.errors import RsadaptError
from rsadapt_gwc_timm.blocks import groupwise_correlation_volume
from rsadapt_gwc_timm.model import timm_available


def gwc_timm_tiny(**kwargs):
    return rsadapt.create_model("gwc_timm_tiny", **kwargs)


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


def test_timm_backbone_missing_is_a_clear_error():
    if timm_available():
        pytest.skip("timm is installed: the error path does not apply")
    with pytest.raises(RsadaptError, match=r"needs timm \(pip install 'rsadapt\[timm\]'\)"):
        rsadapt.create_model("gwc_timm", backbone="resnet18")
    assert rsadapt.create_model("gwc_timm").backbone_name == "basic"


# A ResNet, a ConvNeXt (no stride-2 level) and an EfficientNet: three feature pyramids the neck must fit.
TIMM_BACKBONES = ("resnet18", "convnext_atto", "efficientnet_b0")
ROOT = Path(__file__).resolve().parents[1]


def require_timm() -> None:
    if timm_available():
        return
    if os.environ.get("RSADAPT_REQUIRE_TIMM"):
        pytest.fail("RSADAPT_REQUIRE_TIMM is set but timm does not import in this venv")
    pytest.skip("timm does not import here (`make test-timm` runs the timm tests)")


@pytest.mark.parametrize("backbone", TIMM_BACKBONES)
@pytest.mark.parametrize("in_chans", [1, 4])
def test_timm_backbone_forward_backward_any_size(backbone, in_chans):
    require_timm()
    torch.manual_seed(0)
    model = rsadapt.create_model("gwc_timm", backbone=backbone, pretrained_backbone=False, in_chans=in_chans,
                                 disp_range=(0, 24))
    assert model.timm_backbone and model.backbone_name == backbone
    # stages deeper than 1/16 are never used: they are not built (no dead parameters, no 1/32 padding)
    assert max(model.backbone.feature_info.reduction()) == 16 and model.divisor == 16
    assert model.arch_kwargs == {"backbone": backbone, "pretrained_backbone": False}
    left, right = torch.randn(2, in_chans, 50, 90), torch.randn(2, in_chans, 50, 90)
    out = model(left, right)
    assert out.disparity.shape == (2, 1, 50, 90)
    sum(p.disparity.mean() for p in out.multiscale).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing[:5]
    model.eval()
    with torch.inference_mode():
        pred = model(left, right).disparity
    assert pred.min() >= 0 and pred.max() <= 20 + 1e-4  # candidates 0, 4, …, 20


@pytest.mark.parametrize("backbone", TIMM_BACKBONES)
def test_timm_card_pins_the_backbone_and_reloads_bit_for_bit(tmp_path, backbone):
    require_timm()
    from rsadapt import zoo

    torch.manual_seed(0)
    model = rsadapt.adapt(rsadapt.create_model("gwc_timm", backbone=backbone, disp_range=(0, 24)),
                          disp_range=(-8, 16), normalization="image").eval()
    assert model.card.arch_kwargs == {"backbone": backbone}
    rsadapt.save_pretrained(model, tmp_path / f"gwc_timm.{backbone}")
    loaded = zoo.load_model(f"local-dir:{tmp_path / f'gwc_timm.{backbone}'}", pretrained=True).eval()
    assert loaded.network.backbone_name == backbone and loaded.network.timm_backbone
    gen = torch.Generator().manual_seed(1)
    left = torch.rand(1, 3, 48, 80, generator=gen) * 2047
    right = torch.roll(left, 3, dims=-1)
    with torch.inference_mode():
        assert torch.equal(model(left, right).disparity, loaded(left, right).disparity)


def test_timm_default_backbone_is_resnet18_and_recorded():
    require_timm()
    net = rsadapt.create_model("gwc_timm", disp_range=(0, 16))
    assert net.backbone_name == "resnet18" and net.arch_kwargs == {"backbone": "resnet18"}


@pytest.mark.parametrize("backbone", ["resnet18", "convnext_atto"])
def test_timm_backbone_learns_a_known_positive_shift_on_real_texture(us3d_dir, backbone):
    """Gradients reach through a timm backbone: two crops of real texture, two shifts, a small head."""
    require_timm()
    left, right, target = _shifted_texture_pairs(us3d_dir, shifts=(5, 13))
    torch.manual_seed(0)
    model = rsadapt.create_model("gwc_timm", backbone=backbone, disp_range=(0, 32), feature_ch=32, groups=8,
                                 volume_ch=8)
    _fit(model, left, right, target, steps=30)
    model.eval()
    with torch.inference_mode():
        err = (model(left, right).disparity - target)[..., 8:-8, 16:-16].abs()
    for i, d in enumerate((5, 13)):
        assert err[i].mean() < 1.5, (backbone, d, err[i].mean().item())


def _shifted_texture_pairs(us3d_dir, shifts, h=64, w=128):
    tifffile = pytest.importorskip("tifffile")
    tile = tifffile.imread(sorted((us3d_dir / "left").glob("*.tif"))[0]).astype(np.float32)

    def pair(y0, x0, d):  # left(x) = T(x0 + x), right(x') = T(x0 + d + x'): left x is at x' = x − d
        left, right = tile[y0:y0 + h, x0:x0 + w], tile[y0:y0 + h, x0 + d:x0 + d + w]
        mean, std = left.mean((0, 1)), left.std((0, 1)) + 1e-6
        return [torch.from_numpy(((a - mean) / std).transpose(2, 0, 1).copy()) for a in (left, right)]

    pairs = [pair(y0, x0, d) for (y0, x0), d in zip(((300, 300), (600, 500)), shifts)]
    target = torch.tensor(shifts, dtype=torch.float32).view(len(shifts), 1, 1, 1)
    return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs]), target


def _fit(model, left, right, target, steps):
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        out = model(left, right)
        loss = sum(wt * F.smooth_l1_loss(p.disparity, target.expand_as(p.disparity))
                   for wt, p in zip((0.5, 1.0), out.multiscale))
        opt.zero_grad()
        loss.backward()
        opt.step()


# --- a card made in one venv, loaded in the other ------------------------------------------------------
_OTHER_VENV_SCRIPT = r"""
import json, sys
import numpy as np, torch, rsadapt
from rsadapt import zoo
from rsadapt.errors import RsadaptError
from rsadapt_gwc_timm.model import timm_available
action, model_dir, pair, out = sys.argv[1:5]
if action == "save":
    torch.manual_seed(0)
    net = rsadapt.create_model("gwc_timm", disp_range=(0, 16))
    rsadapt.save_pretrained(rsadapt.adapt(net, disp_range=(-8, 8), normalization="image"), model_dir)
try:
    model = zoo.load_model("local-dir:" + model_dir, pretrained=True).eval()
except RsadaptError as exc:
    print(json.dumps({"error": str(exc), "timm": timm_available()}))
    sys.exit(0)
arrays = np.load(pair)
with torch.inference_mode():
    disp = model(torch.from_numpy(arrays["left"]), torch.from_numpy(arrays["right"])).disparity.numpy()
np.save(out, disp)
print(json.dumps({"backbone": model.network.backbone_name, "timm": timm_available(), "torch": torch.__version__}))
"""


def _other_python() -> str:
    other = os.environ.get("RSADAPT_OTHER_PYTHON")
    if not other:
        pytest.skip("RSADAPT_OTHER_PYTHON is not set (`make test-timm` sets it to the main venv's python)")
    if not Path(other).is_file():
        pytest.fail(f"RSADAPT_OTHER_PYTHON={other} does not exist")
    return other


def _run_other(action: str, model_dir: Path, pair: Path, out: Path) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([_other_python(), "-c", _OTHER_VENV_SCRIPT, action, str(model_dir), str(pair), str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _pair_file(tmp_path: Path) -> tuple[Path, torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(0)
    left = (rng.random((1, 3, 48, 80)) * 255).astype(np.float32)
    right = np.roll(left, 3, axis=-1)
    np.savez(tmp_path / "pair.npz", left=left, right=right)
    return tmp_path / "pair.npz", torch.from_numpy(left), torch.from_numpy(right)


def _predict_here(model_dir: Path, left, right) -> np.ndarray:
    from rsadapt import zoo

    model = zoo.load_model(f"local-dir:{model_dir}", pretrained=True).eval()
    with torch.inference_mode():
        return model(left, right).disparity.numpy()


def test_a_default_card_made_here_rebuilds_the_same_network_in_the_other_venv_or_errors_clearly(tmp_path):
    other = _other_python()  # noqa: F841 - skip early when unset
    pair, left, right = _pair_file(tmp_path)
    torch.manual_seed(0)
    net = rsadapt.create_model("gwc_timm", disp_range=(0, 16))
    here = net.backbone_name
    rsadapt.save_pretrained(rsadapt.adapt(net, disp_range=(-8, 8), normalization="image"), tmp_path / "gwc_timm.here")
    card = json.loads((tmp_path / "gwc_timm.here" / "card.json").read_text())
    assert card["arch_kwargs"] == {"backbone": here}
    result = _run_other("load", tmp_path / "gwc_timm.here", pair, tmp_path / "other.npy")
    if here != "basic" and not result["timm"]:
        # a timm card where timm does not import: refused with the reason, never another network
        assert "error" in result, result
        assert f"gwc_timm backbone {here!r} needs timm" in result["error"]
        return
    assert result.get("backbone") == here, result
    expected = _predict_here(tmp_path / "gwc_timm.here", left, right)
    np.testing.assert_allclose(np.load(tmp_path / "other.npy"), expected, atol=1e-4)


def test_a_default_card_made_in_the_other_venv_rebuilds_the_same_network_here(tmp_path):
    pair, left, right = _pair_file(tmp_path)
    result = _run_other("save", tmp_path / "gwc_timm.other", pair, tmp_path / "other.npy")
    assert "error" not in result, result
    card = json.loads((tmp_path / "gwc_timm.other" / "card.json").read_text())
    assert card["arch_kwargs"] == {"backbone": result["backbone"]}
    if result["backbone"] != "basic" and not timm_available():
        with pytest.raises(RsadaptError, match="needs timm"):
            _predict_here(tmp_path / "gwc_timm.other", left, right)
        return
    np.testing.assert_allclose(_predict_here(tmp_path / "gwc_timm.other", left, right), np.load(tmp_path / "other.npy"),
                               atol=1e-4)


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


def test_a_pretrained_backbone_is_recorded_as_not_to_download_again(monkeypatch):
    """The weights file holds the trained backbone: rebuilding from the card must not fetch ImageNet weights
    (nothing may be downloaded on a machine that only loads a model)."""
    import rsadapt_gwc_timm.model as gm

    calls = []
    real_build = gm.build_backbone

    def offline_build(name, in_chans, width, pretrained):
        calls.append(pretrained)
        return real_build("basic", in_chans, width, False)[:2] + (True,)

    monkeypatch.setattr(gm, "build_backbone", offline_build)
    net = rsadapt.create_model("gwc_timm", backbone="resnet18", pretrained_backbone=True, disp_range=(0, 16))
    assert calls == [True] and net.arch_kwargs == {"backbone": "resnet18", "pretrained_backbone": False}
    model = rsadapt.adapt(net, disp_range=(-8, 8), normalization="image")
    from rsadapt.adapter import build_from_card

    build_from_card(model.card)
    assert calls == [True, False]
