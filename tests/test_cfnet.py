"""CFNet plugin: fidelity to the authors' state_dict, signed ranges, gradients, cascade clamps, fast
inference. The contracts every network keeps (bad inputs, band adaptation, odd sizes, learning a known
shift) are in test_models_registry."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import rsadapt
from rsadapt.errors import RsadaptError
from rsadapt_cfnet import cost
from rsadapt.nn import load_weights
from rsadapt_cfnet import LOSS_WEIGHTS

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
REFERENCE = SHARED / "reference" / "cfnet_state_dict_shapes.json"
UNUSED = ("combine1.combine3.", "combine1.redir3.")  # in the authors' model, never called
RANGE_PARAMS = ("gamma_s3", "beta_s3", "gamma_s2", "beta_s2")
SIGNED = (-24, 8)


def cfnet_tiny(**kwargs):
    return rsadapt.create_model("cfnet_tiny", **kwargs)


def _pair(b=1, c=3, h=64, w=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, c, h, w, generator=g), torch.randn(b, c, h, w, generator=g)


def test_registered_variants():
    for name in ("cfnet", "cfnet_lite", "cfnet_tiny"):
        entry = rsadapt.model_entry(name)
        assert entry.capabilities.signed_range and entry.capabilities.divisor == 32
        assert entry.loss_weights == LOSS_WEIGHTS
    # stage weights (0.5, 1, 2) × in-stage weights (0.5, 0.7, 1)
    assert LOSS_WEIGHTS == pytest.approx((0.25, 0.35, 0.5, 0.5, 0.7, 1.0, 1.0, 1.4, 2.0))


def test_state_dict_matches_authors():
    if not REFERENCE.exists():
        pytest.skip(f"reference file absent: {REFERENCE}")
    reference = json.loads(REFERENCE.read_text())
    model = rsadapt.create_model("cfnet", disp_range=(0, 256))
    shapes = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert shapes == reference
    assert sum(p.numel() for p in model.parameters()) == 23_051_396
    # a checkpoint as the authors save it (DataParallel prefix, {"model": ...}) loads strictly
    ckpt = {"model": {f"module.{k}": torch.full(v.shape, 0.5) for k, v in model.state_dict().items()}}
    load_weights(model, ckpt)
    assert torch.all(model.dres3.conv1[0][0].weight == 0.5)


def test_volumes_match_definition_on_signed_candidates():
    left, right = torch.randn(1, 8, 3, 20), torch.randn(1, 8, 3, 20)
    first, count = -5, 8
    gwc = cost.groupwise_volume(left, right, first, count, groups=2)
    cat = cost.concat_volume(left, right, first, count)
    for k in range(count):
        d = first + k
        for x in range(20):
            if 0 <= x - d < 20:
                want = (left[..., x] * right[..., x - d]).view(1, 2, 4, 3).mean(2)
                assert torch.allclose(gwc[:, :, k, :, x], want, atol=1e-6)
                assert torch.equal(cat[:, 8:, k, :, x], right[..., x - d])
            else:
                assert not gwc[:, :, k, :, x].any() and not cat[:, :, k, :, x].any()
    # the per-pixel (cascade) warp agrees with the grid volume for integer samples
    samples = torch.full((1, 1, 3, 20), -3.0)
    warped = cost.warp_right(right, samples, bilinear=False)
    assert torch.equal(warped[:, :, 0], cat[:, 8:, 2])


def test_tiny_train_forward_backward_signed():
    torch.manual_seed(0)
    model = cfnet_tiny(disp_range=SIGNED).train()
    left, right = _pair(b=2)
    out = model(left, right)
    assert len(out.multiscale) == 9 == len(LOSS_WEIGHTS)
    # all nine at full resolution, as the authors compute their loss
    assert [p.scale for p in out.multiscale] == [1] * 9
    assert [p.name for p in out.multiscale] == [f"{s}.{o}" for s in ("fused", "cascade4", "cascade2")
                                                for o in ("pre", "hg1", "hg2")]
    assert out.disparity.shape == (2, 1, 64, 128)
    lo, hi = model.fused_range
    assert (lo, hi) == (-32, 32)
    for p in out.multiscale:
        assert p.disparity.shape == (2, 1, 64, 128)
        assert torch.isfinite(p.disparity).all()
        # fused: an expectation over the grid; cascade: clamped at dmin below, loosely above (as the authors)
        bound = (lo, hi) if p.name.startswith("fused") else (SIGNED[0], SIGNED[0] + 2 * (SIGNED[1] - SIGNED[0]))
        assert p.disparity.min() >= bound[0] and p.disparity.max() < bound[1], p.name
    sum(w * p.disparity.abs().mean() for w, p in zip(LOSS_WEIGHTS, out.multiscale)).backward()
    for name, param in model.named_parameters():
        structurally_idle = name.startswith(UNUSED) or name in RANGE_PARAMS  # integer samples cut the graph
        has_grad = param.grad is not None and bool(param.grad.abs().sum() > 0)
        assert has_grad != structurally_idle, name


def test_differentiable_range_trains_s_and_eps():
    torch.manual_seed(0)
    model = cfnet_tiny(disp_range=SIGNED, differentiable_range=True).train()
    out = model(*_pair())
    sum(p.disparity.mean() for p in out.multiscale).backward()
    for name in RANGE_PARAMS:
        grad = getattr(model, name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().item() > 0, name


def test_eval_fields_and_odd_sizes():
    model = cfnet_tiny(disp_range=SIGNED).eval()
    with torch.inference_mode():
        out = model(*_pair(h=70, w=130))
    assert out.disparity.shape == (1, 1, 70, 130) and out.multiscale == []
    assert out.extras["uncertainty"].shape == (1, 1, 70, 130) and (out.extras["uncertainty"] >= 0).all()
    assert out.disparity.min() >= SIGNED[0] and out.disparity.max() < SIGNED[0] + 2 * (SIGNED[1] - SIGNED[0])


def test_pyramid_pooling_kernels_as_the_authors():
    from rsadapt_cfnet.blocks import pool_kernels

    # 1/32 map of a 256² input: pool sizes linspace(2, 8, 4) → 2, 4, 6, 8 → kernels 8 // size, reversed
    assert pool_kernels(8, 8) == [(1, 1), (1, 1), (2, 2), (4, 4)]
    assert pool_kernels(8, 16) == [(1, 2), (1, 2), (2, 4), (4, 8)]
    assert pool_kernels(1, 4) == [(1, 4), (1, 4), (1, 4), (1, 2)]  # thinner than the original allows


def test_cascade_clamp_modes():
    from rsadapt_cfnet.model import stage_clamp

    assert stage_clamp((0, 192), 4) == (0, 192) and stage_clamp((0, 192), 2) == (0, 192)  # authors: [0, maxdisp]
    assert stage_clamp((-24, 8), 4) == (-6, 26)
    assert stage_clamp((-24, 8), 4, "range") == (-6, 1)
    with pytest.raises(RsadaptError, match="range_clamp='tight' not one of authors, range"):
        cfnet_tiny(disp_range=SIGNED, range_clamp="tight")
    model = cfnet_tiny(disp_range=SIGNED, range_clamp="range").eval()
    with torch.inference_mode():
        disp = model(*_pair()).disparity
    assert disp.min() >= SIGNED[0] and disp.max() <= SIGNED[1] - 2  # inside [dmin, dmax − 1 px at 1/2]


def test_training_outputs_are_full_resolution_softmax_of_upsampled_costs():
    logits = torch.randn(1, 1, 4, 3, 5)
    got = cost.regress_full_resolution(logits, first=-2, scale=8, size=(24, 40))
    up = F.interpolate(logits, (32, 24, 40), mode="trilinear", align_corners=True)[:, 0]
    values = torch.arange(-16, 16, dtype=torch.float32).view(1, -1, 1, 1)
    assert torch.allclose(got, (up.softmax(1) * values).sum(1, keepdim=True), atol=1e-5)
    assert got.shape == (1, 1, 24, 40) and got.min() >= -16 and got.max() < 16


def test_supervised_loss_compares_all_nine_outputs_at_full_resolution():
    from rsadapt.losses import build_loss

    torch.manual_seed(0)
    model = cfnet_tiny(disp_range=SIGNED).train()
    left, right = _pair(b=2)
    gt = torch.full((2, 1, 64, 128), -3.0)
    gt[0, :, :8] = 40.0  # outside [dmin, dmax): ignored, as the authors' mask
    result = build_loss("supervised", arch="cfnet_tiny")(model, {"left": left, "right": right, "disp": gt})
    preds = result.output.multiscale
    keep = gt < SIGNED[1]
    want = sum(w * F.smooth_l1_loss(p.disparity[keep], gt[keep]) for w, p in zip(LOSS_WEIGHTS, preds))
    assert len(preds) == 9 and float(result.total.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    assert float(result.total.detach()) > 0.1


def _plain_forward(model, left, right):
    """The network through PyTorch's own convs (``no_grad``: BN folded afresh each call, no oneDNN
    post-ops, no one-output-head rewrite, no cache)."""
    from rsadapt_cfnet import blocks

    saved = blocks._onednn
    blocks._onednn = lambda x: False
    try:
        with torch.no_grad():
            return model(left, right).disparity
    finally:
        blocks._onednn = saved


def _float_noise_apart(a, b):
    """As the golden test: the integer cascade samples (floor / ceil of the search range) may round
    differently at a few pixels, so mean and 99th percentile, not the maximum."""
    diff = (a - b).abs().flatten()
    assert float(diff.mean()) < 1e-3 and float(diff.quantile(0.99)) < 1e-2, (diff.mean(), diff.max())


def test_fast_inference_equals_reference_ops_and_follows_weight_changes():
    """The inference path (cached folded BN, fused residual sums, one-output heads as 2D convs,
    chunked Mish) gives the reference ops' output; after the weights change in place or in a copy
    it gives exactly what a fresh model with those weights gives (no stale cached weights)."""
    import copy

    torch.manual_seed(0)
    model = cfnet_tiny(disp_range=SIGNED).eval()
    left, right = _pair(h=64, w=96, seed=3)
    with torch.inference_mode():
        fast = model(left, right).disparity
    _float_noise_apart(fast, _plain_forward(model, left, right))

    def fresh(state):
        twin = cfnet_tiny(disp_range=SIGNED).eval()
        twin.load_state_dict(state)
        with torch.inference_mode():
            return twin(left, right).disparity

    copied = copy.deepcopy(model)  # carries the cache, keyed to the original's tensors
    with torch.no_grad():
        copied.feature_extraction.firstconv[0][0].weight.mul_(0.5)
    with torch.inference_mode():
        halved = copied(left, right).disparity
        assert torch.equal(model(left, right).disparity, fast)
    assert (halved - fast).abs().max() > 1e-2 and torch.equal(halved, fresh(copied.state_dict()))
    model.load_state_dict(cfnet_tiny(disp_range=SIGNED).state_dict())  # in place: the cache is stale
    with torch.inference_mode():
        changed = model(left, right).disparity
    assert (changed - fast).abs().max() > 1e-2 and torch.equal(changed, fresh(model.state_dict()))


@pytest.mark.parametrize("channels,depth,bias", [(5, 7, False), (3, 2, True)])
def test_single_output_and_residual_convs_match_conv3d(channels, depth, bias):
    from rsadapt_cfnet import blocks

    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, channels, depth, 9, 11, generator=g)
    w1, w4 = torch.randn(1, channels, 3, 3, 3, generator=g), torch.randn(4, channels, 3, 3, 3, generator=g)
    b = torch.randn(1, generator=g) if bias else None
    residual = torch.randn(2, 4, depth, 9, 11, generator=g)
    with torch.inference_mode():
        one = blocks.conv3d(x, w1, b, (1, 1, 1), (1, 1, 1))
        summed = blocks.conv3d(x, w4, None, (1, 1, 1), (1, 1, 1), add=residual)
    assert torch.allclose(one, F.conv3d(x, w1, b, 1, 1), atol=1e-4)
    assert torch.allclose(summed, F.conv3d(x, w4, None, 1, 1) + residual, atol=1e-4)


def test_mish_inference_path_equals_f_mish_in_every_layout(monkeypatch):
    """The chunked x − 2x/((1+eˣ)²+1) Mish against PyTorch's own, over several chunks (a short last
    one), channels-last volumes, the fused residual sum and values whose exponential overflows."""
    from rsadapt_cfnet import blocks

    monkeypatch.setattr(blocks, "_CHUNK_PER_THREAD", 97)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, 5, 3, 7, 11, generator=g) * 6
    x.view(-1)[:4] = torch.tensor([100.0, -100.0, 0.0, 89.0])  # e^100 overflows float32
    add = torch.randn(x.shape, generator=g)
    for layout in (torch.contiguous_format, torch.channels_last_3d):
        xl, al = x.contiguous(memory_format=layout), add.contiguous(memory_format=layout)
        with torch.inference_mode():
            plain = blocks.mish(xl)
            summed = blocks.mish(xl.clone(), add=al)
        assert torch.equal(xl, x)  # not in place unless asked
        assert plain.stride() == xl.stride()
        assert torch.allclose(plain, F.mish(x), atol=2e-6, rtol=0)
        assert torch.allclose(summed, F.mish(x + add), atol=2e-6, rtol=0)
        assert float(plain.reshape(-1)[0]) == 100.0 and abs(float(plain.reshape(-1)[1])) < 1e-30


def test_cascade_volume_by_row_gather_matches_its_definition(monkeypatch):
    """The inference cascade volume (rows gathered from a pixel table, group means as a matrix
    product over runs of pixels) against the definition per pixel: group-wise correlation with the
    right pixel x − s, the left concat features, the right ones at x − s, then s; zero where x − s
    leaves the image. Runs of 5 pixels split every image row."""
    monkeypatch.setattr(cost, "_CHUNK_BYTES", 5 * 4 * 8 // max(1, torch.get_num_threads()))
    g = torch.Generator().manual_seed(5)
    b, c, cc, groups, h, w, n = 2, 8, 3, 2, 3, 7, 4
    left = {"gw3": torch.randn(b, c, h, w, generator=g), "concat3": torch.randn(b, cc, h, w, generator=g)}
    right = {"gw3": torch.randn(b, c, h, w, generator=g), "concat3": torch.randn(b, cc, h, w, generator=g)}
    samples = torch.randint(-4, 9, (b, n, h, w), generator=g).float()
    with torch.inference_mode():
        volume = cost.cascade_volume(left, right, 3, samples, groups, bilinear=False)
    assert volume.shape == (b, groups + 2 * cc + 1, n, h, w)
    assert volume.is_contiguous(memory_format=torch.channels_last_3d)
    outside = 0
    for i in range(b):
        for k in range(n):
            for y in range(h):
                for x in range(w):
                    s = int(samples[i, k, y, x])
                    got = volume[i, :, k, y, x]
                    assert torch.equal(got[groups:groups + cc], left["concat3"][i, :, y, x])
                    assert float(got[-1]) == s
                    if 0 <= x - s < w:
                        prod = left["gw3"][i, :, y, x] * right["gw3"][i, :, y, x - s]
                        assert torch.allclose(got[:groups], prod.view(groups, -1).mean(1), atol=1e-6)
                        assert torch.equal(got[groups + cc:-1], right["concat3"][i, :, y, x - s])
                    else:
                        outside += 1
                        assert not got[:groups].any() and not got[groups + cc:-1].any()
    assert outside > 10
    with torch.enable_grad():  # the training path (grid sampling) gives the same volume
        assert torch.allclose(cost.cascade_volume(left, right, 3, samples, groups, bilinear=False), volume, atol=1e-6)
    # fractional samples are not whole pixels: inference keeps the grid sample's nearest rounding
    fractional = samples + 0.4 * torch.sign(torch.randn(samples.shape, generator=g))
    with torch.inference_mode():
        near = cost.cascade_volume(left, right, 3, fractional, groups, bilinear=False)
    with torch.enable_grad():
        assert torch.allclose(near, cost.cascade_volume(left, right, 3, fractional, groups, bilinear=False))


def test_upconv_phase_kernels_equal_upsample_then_conv():
    """Inference upconv (four 2×2 phase kernels on the coarse map, interleaved) against nearest ×2
    upsampling then the 3×3 conv + BN + Mish, on an odd-sized batch; its cached kernels follow a
    weight change."""
    from rsadapt_cfnet.blocks import _upconv

    torch.manual_seed(6)
    up = _upconv(6, 5).eval()
    bn = up[1][1]
    with torch.no_grad():
        bn.running_mean.normal_()
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.normal_()
    x = torch.randn(2, 6, 5, 9)

    def reference():
        with torch.no_grad():
            return F.mish(bn(F.conv2d(F.interpolate(x, scale_factor=2, mode="nearest"), up[1][0].weight, None, 1, 1)))

    with torch.inference_mode():
        fast = up(x)
    if torch.backends.mkldnn.is_available():  # the phase-kernel path ran (it alone caches its kernels)
        assert up.__dict__["_folded_cache"][1].shape == (4 * 5, 6, 2, 2)
    assert fast.shape == (2, 5, 10, 18) and torch.allclose(fast, reference(), atol=1e-5)
    with torch.no_grad():
        up[1][0].weight.mul_(-1)
    with torch.inference_mode():
        flipped = up(x)
    assert (flipped - fast).abs().max() > 0.1 and torch.allclose(flipped, reference(), atol=1e-5)


def test_fused_volume_at_inference_is_the_groupwise_and_concat_volumes(monkeypatch):
    """The inference fused volume (rows gathered over split runs, channels-last, no 5-D product) is
    [group-wise volume, concat volume] of the definition-tested functions above, over signed
    candidates with some outside the image."""
    monkeypatch.setattr(cost, "_CHUNK_BYTES", 7 * 4 * 8 // max(1, torch.get_num_threads()))
    g = torch.Generator().manual_seed(7)
    left = {"gw4": torch.randn(2, 8, 3, 20, generator=g), "concat4": torch.randn(2, 3, 3, 20, generator=g)}
    right = {"gw4": torch.randn(2, 8, 3, 20, generator=g), "concat4": torch.randn(2, 3, 3, 20, generator=g)}
    with torch.inference_mode():
        fused = cost.fused_volume(left, right, 4, -6, 9, groups=2)
    want = torch.cat((cost.groupwise_volume(left["gw4"], right["gw4"], -6, 9, groups=2),
                      cost.concat_volume(left["concat4"], right["concat4"], -6, 9)), 1)
    assert fused.is_contiguous(memory_format=torch.channels_last_3d)
    assert fused.shape == want.shape and torch.allclose(fused, want, atol=1e-6)
    assert not want[:, :, 0, :, 14:].any() and want[:, :, 0, :, :14].abs().min() > 0  # d = −6: x − d ≥ 20 for x ≥ 14
