"""The plugins' CPU fast paths (conv + BN folding caches) with models built or loaded in inference mode."""
from __future__ import annotations

import pytest
import torch

from rsadapt import zoo


@pytest.mark.parametrize("tag", ["hmsmnet_lite.synth", "cfnet_lite.synth"])
def test_model_loaded_under_inference_mode_predicts_as_a_normal_one(tag):
    gen = torch.Generator().manual_seed(0)
    blocks = torch.rand(1, 3, 16, 26, generator=gen) * 150 + 40  # 4-px blocks: a texture the models match
    tex = blocks.repeat_interleave(4, 2).repeat_interleave(4, 3) + torch.rand(1, 3, 64, 104, generator=gen) * 20
    left, right = tex[..., 4:100], tex[..., 2:98]  # right(x + 2) = left(x): d = -2
    normal = zoo.load_model(tag).eval()
    with torch.inference_mode():
        ref = normal(left, right).disparity
        inside = zoo.load_model(tag).eval()  # its weights are inference tensors: no version counter
        first = inside(left, right).disparity
        again = inside(left, right).disparity  # the folded weights come from the cache
    assert torch.equal(first, again)
    assert float((first - ref).abs().max()) < 1e-4
    assert abs(float(first[..., 8:-8, 16:-16].median()) + 2.0) < 1.0


def _fused_ops(model, left, right) -> set[str]:
    """The private oneDNN fused primitives one inference runs (profiler op names; PyTorch's own conv
    dispatch may still pick oneDNN kernels, ``aten::mkldnn_convolution``, by its own rules)."""
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU]) as prof:
        model(left, right)
    return {e.key for e in prof.key_averages() if "mkldnn" in e.key and "pointwise" in e.key}


@pytest.mark.parametrize("tag", ["hmsmnet_lite.synth", "cfnet_lite.synth"])
def test_pytorch_switches_turn_the_onednn_fast_path_off(tag):
    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    model = zoo.load_model(tag).eval()
    left = torch.rand(1, 3, 64, 96) * 200
    right = torch.roll(left, -2, dims=3)
    assert _fused_ops(model, left, right), "the fast path should run by default"
    with torch.backends.mkldnn.flags(enabled=False):
        assert _fused_ops(model, left, right) == set()
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        assert _fused_ops(model, left, right) == set()
    finally:
        torch.use_deterministic_algorithms(was)
    with torch.inference_mode(), torch.backends.mkldnn.flags(enabled=False):
        portable = model(left, right).disparity
    with torch.inference_mode():
        fast = model(left, right).disparity
    assert float((portable - fast).abs().max()) < 1e-3  # the same network, other kernels
