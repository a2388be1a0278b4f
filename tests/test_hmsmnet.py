"""HMSMNet plugin: size, signed candidates, cost volume, band adaptation, known-shift learning."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import rsadapt
from rsadapt.errors import RsadaptError
from rsadapt_hmsmnet.blocks import central_gradients, concat_cost_volume
from rsadapt_hmsmnet.model import hmsmnet_tiny


def count(model) -> int:
    return sum(p.numel() for p in model.parameters())


def test_faithful_parameter_count_matches_paper():
    n = count(rsadapt.create_model("hmsmnet", in_chans=3))
    assert abs(n - 1.31e6) / 1.31e6 < 0.01, n


def test_lite_is_about_a_quarter_and_tiny_smaller():
    full, lite, tiny = (count(rsadapt.create_model(n)) for n in ("hmsmnet", "hmsmnet_lite", "hmsmnet_tiny"))
    assert 0.2 < lite / full < 0.3
    assert tiny < lite


@pytest.mark.parametrize("shape", [(1, 3, 50, 77), (2, 3, 64, 128)])
def test_any_size_output_shapes(shape):
    torch.manual_seed(0)
    model = rsadapt.create_model("hmsmnet_tiny", disp_range=(-24, 20))
    left, right = torch.randn(shape), torch.randn(shape)
    out = model(left, right)
    b, _, h, w = shape
    assert out.disparity.shape == (b, 1, h, w)
    assert [p.scale for p in out.multiscale] == [16, 8, 4, 1]
    for p in out.multiscale:
        assert p.disparity.shape == (b, 1, math.ceil(h / p.scale), math.ceil(w / p.scale))
    (out.disparity.mean() + sum(p.disparity.mean() for p in out.multiscale)).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_range_rounded_outward_to_16_and_validated():
    assert rsadapt.create_model("hmsmnet_tiny", disp_range=(-20, 10)).disp_range == (-32, 16)
    assert rsadapt.create_model("hmsmnet_tiny", disp_range=(-32, 16)).disp_range == (-32, 16)
    for bad in [(5, 5), (10, -3)]:
        with pytest.raises(RsadaptError, match="dmin < dmax"):
            rsadapt.create_model("hmsmnet_tiny", disp_range=bad)
    from rsadapt_hmsmnet.model import hmsmnet_tiny
    with pytest.raises(RsadaptError, match="dmin < dmax"):
        hmsmnet_tiny(disp_range=(8, 4))
    with pytest.raises(RsadaptError, match="unknown argument"):
        hmsmnet_tiny(widht=3)


def test_candidates_are_signed_and_outputs_follow_them():
    model = rsadapt.create_model("hmsmnet_tiny", disp_range=(-64, 32)).eval()
    for s in (4, 8, 16):
        cands = model.regress[f"s{s}"].candidates
        assert torch.equal(cands, torch.arange(-64 // s, 32 // s, dtype=torch.float32) * s)
    # An all-negative range: each soft-argmin estimate is a convex mix of negative candidates.
    model = rsadapt.create_model("hmsmnet_tiny", disp_range=(-64, -16)).eval()
    torch.manual_seed(1)
    with torch.inference_mode():
        out = model(torch.randn(1, 3, 64, 64), torch.randn(1, 3, 64, 64))
    for p in out.multiscale[:3]:
        assert p.disparity.max() <= -16 - p.scale + 1e-4 and p.disparity.min() >= -64 - 1e-4


def test_concat_volume_matches_its_definition_for_signed_shifts():
    torch.manual_seed(0)
    left, right = torch.randn(2, 3, 4, 11), torch.randn(2, 3, 4, 11)
    kmin, kmax = -4, 3
    vol = concat_cost_volume(left, right, kmin, kmax)
    assert vol.shape == (2, 6, kmax - kmin, 4, 11)
    for i, k in enumerate(range(kmin, kmax)):
        for x in range(11):
            inside = 0 <= x - k < 11  # the authors zero-pad both halves where x − k leaves the image
            zero = torch.zeros_like(right[..., 0])
            assert torch.equal(vol[:, :3, i, :, x], left[..., x] if inside else zero)
            assert torch.equal(vol[:, 3:, i, :, x], right[..., x - k] if inside else zero)


def test_central_differences():
    ramp = torch.arange(6.0).view(1, 1, 1, 6).expand(1, 1, 5, 6) * 3 + torch.arange(5.0).view(1, 1, 5, 1)
    gx, gy = central_gradients(ramp)
    assert torch.equal(gx[..., 1:-1], torch.full_like(gx[..., 1:-1], 6.0))  # I(x+1) − I(x−1) = 2·3
    assert torch.equal(gy[..., 1:-1, :], torch.full_like(gy[..., 1:-1, :], 2.0))
    assert torch.equal(gx[..., 0], torch.full_like(gx[..., 0], 3.0))  # replicated border


def test_rgb_weights_load_into_one_band_model_as_band_sums():
    torch.manual_seed(0)
    rgb = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=3).eval()
    gray = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=1).eval()
    gray.load_state_dict(rgb.state_dict(), strict=True)
    assert torch.allclose(gray.features.conv1[0].weight, rgb.features.conv1[0].weight.sum(1, keepdim=True))
    left, right = torch.randn(1, 1, 32, 48), torch.randn(1, 1, 32, 48)
    with torch.inference_mode():
        a = rgb(left.expand(-1, 3, -1, -1), right.expand(-1, 3, -1, -1)).disparity
        b = gray(left, right).disparity
    assert torch.allclose(a, b, atol=1e-3)  # float noise through ten residual blocks


def test_bad_inputs_raise_rsadapt_error():
    model = rsadapt.create_model("hmsmnet_tiny")
    with pytest.raises(RsadaptError, match="in_chans=3"):
        model(torch.zeros(1, 1, 32, 32), torch.zeros(1, 1, 32, 32))
    with pytest.raises(RsadaptError, match="one shape"):
        model(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 48))


def shifted_pair(tile: np.ndarray, y0: int, x0: int, d: int, h: int = 64, w: int = 128):
    """Left crop and a right crop with x_right = x_left − d, both z-scored with the left's statistics."""
    left, right = tile[y0:y0 + h, x0:x0 + w], tile[y0:y0 + h, x0 - d:x0 - d + w]
    mean, std = left.mean((0, 1)), left.std((0, 1)) + 1e-6
    as_tensor = lambda a: torch.from_numpy(((a - mean) / std).transpose(2, 0, 1).copy()).float()
    return as_tensor(left), as_tensor(right)


def test_learns_a_known_negative_shift_on_real_texture(us3d_dir):
    tifffile = pytest.importorskip("tifffile")
    tile = tifffile.imread(sorted((us3d_dir / "left").glob("*.tif"))[0]).astype(np.float32)
    # Primary pair: d = −5 (right(x + 5) = left(x)); a second crop at d = +3 rules out a constant output.
    shifts = [-5, 3]
    pairs = [shifted_pair(tile, 300, 300, -5), shifted_pair(tile, 600, 500, 3)]
    left = torch.stack([p[0] for p in pairs])
    right = torch.stack([p[1] for p in pairs])
    target = torch.tensor(shifts, dtype=torch.float32).view(2, 1, 1, 1)
    torch.manual_seed(0)
    model = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16))
    weights = rsadapt.model_entry("hmsmnet_tiny").loss_weights
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(200):
        out = model(left, right)
        loss = sum(wt * F.smooth_l1_loss(p.disparity, target.expand_as(p.disparity))
                   for wt, p in zip(weights, out.multiscale))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.inference_mode():
        pred = model(left, right).disparity
    interior = (pred - target)[..., 8:-8, 16:-16].abs()
    for i, d in enumerate(shifts):
        assert interior[i].mean() < 1.0, (d, interior[i].mean().item())
    assert pred[0, ..., 8:-8, 16:-16].median() < 0  # the negative pair really is predicted negative


def test_trains_at_batch_one_on_a_small_crop_with_a_narrow_range():
    # the coarsest hourglass level would otherwise hold one value per channel: batch norm refuses it
    import torch

    import rsadapt

    model = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)).train()
    out = model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64))
    out.disparity.mean().backward()
    assert out.disparity.shape == (1, 1, 64, 64) and torch.isfinite(out.disparity).all()


def test_fused_inference_matches_reference_ops_and_follows_weight_changes():
    """Inference (BN folded and cached, activations and residual sums fused into oneDNN convs,
    channels-last volumes) is as close to the float64 reference as the float32 reference modules
    (autograd on: the plain Sequential path) are, also after new weights are loaded in place."""
    import copy

    torch.manual_seed(0)
    model = hmsmnet_tiny(disp_range=(-32, 16)).eval()
    left = torch.rand(1, 3, 48, 80)
    right = torch.roll(left, 3, 3)

    def both():
        with torch.inference_mode():
            fast = model(left, right).disparity
        with torch.enable_grad():
            ref = model(left, right).disparity.detach()
        with torch.no_grad():
            exact = copy.deepcopy(model).double()(left.double(), right.double()).disparity.float()
        fast_err, ref_err = (fast - exact).abs(), (ref - exact).abs()
        assert float(fast_err.mean()) < 2 * float(ref_err.mean()) + 1e-6, (fast_err.mean(), ref_err.mean())
        assert float(fast_err.max()) < 1e-3
        return fast

    before = both()
    other = hmsmnet_tiny(disp_range=(-32, 16))
    model.load_state_dict(other.state_dict())
    assert (both() - before).abs().max() > 1e-2
