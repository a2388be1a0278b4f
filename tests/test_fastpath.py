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


@pytest.mark.parametrize("kernel,stride,size", [(3, 2, (5, 7, 6)), (2, 2, (4, 3, 5)), (4, 3, (3, 4, 2)),
                                                ((3, 3, 2), (2, 2, 2), (6, 5, 9))])
def test_subpixel_transposed_conv_equals_keras_same_transposed_conv(kernel, stride, size):
    from rsadapt.nn import fastpath
    from rsadapt.nn.tf_ops import ConvTranspose3dSame

    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    gen = torch.Generator().manual_seed(3)
    conv = ConvTranspose3dSame(6, 4, kernel, stride=stride, bias=False)
    conv.weight.data = torch.randn(conv.weight.shape, generator=gen)
    x = torch.randn(1, 6, *size, generator=gen)
    bias = torch.randn(4, generator=gen)
    assert fastpath.subpixel_applies(conv.kernel_size, conv.stride, conv.dilation, conv.groups)
    with torch.no_grad():
        ref = torch.nn.functional.leaky_relu(conv(x) + bias.view(1, -1, 1, 1, 1), 0.3)
        got = fastpath.transpose_same_subpixel(x, conv.weight, bias, conv.kernel_size, conv.stride, "leaky", 0.3)
    assert got.shape == ref.shape == (1, 4, *[n * (stride if isinstance(stride, int) else s)
                                              for n, s in zip(size, stride if isinstance(stride, tuple)
                                                              else (stride,) * 3)])
    assert float((got - ref).abs().max()) < 1e-4 * float(ref.abs().max())


def test_subpixel_path_declines_what_it_cannot_compute():
    from rsadapt.nn import fastpath

    assert not fastpath.subpixel_applies((3, 3, 3), (1, 2, 2), (1, 1, 1), 1)  # k > s + 1 on D: crop offset
    assert not fastpath.subpixel_applies((1, 3, 3), (2, 2, 2), (1, 1, 1), 1)  # k < s: Keras leaves a gap
    assert not fastpath.subpixel_applies((3, 3, 3), (2, 2, 2), (2, 1, 1), 1)
    assert not fastpath.subpixel_applies((3, 3, 3), (2, 2, 2), (1, 1, 1), 2)


@pytest.mark.parametrize("kernel,stride", [((1, 3, 3), 1), ((1, 3, 3), (1, 2, 2)), ((1, 5, 3), 1), ((3, 3, 3), 1)])
def test_fused_3d_conv_equals_the_layers(kernel, stride):
    """Planar (1, kH, kW) kernels run as 2D convs over the volume's planes; the others as 3D convs."""
    from rsadapt.nn import fastpath
    from rsadapt.nn.tf_ops import Conv3dSame

    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    gen = torch.Generator().manual_seed(5)
    conv = Conv3dSame(6, 4, kernel, stride=stride, bias=False)
    conv.weight.data = torch.randn(conv.weight.shape, generator=gen)
    x = torch.randn(2, 6, 5, 9, 8, generator=gen)
    bias = torch.randn(4, generator=gen)
    with torch.no_grad():
        ref = torch.relu(conv(x) + bias.view(1, -1, 1, 1, 1))
        weight = conv.weight.contiguous(memory_format=torch.channels_last_3d)
        got = fastpath.fused_conv(x, conv, weight, bias, "relu", 0.0)
    assert got.shape == ref.shape
    assert got.is_contiguous(memory_format=torch.channels_last_3d)
    assert float((got - ref).abs().max()) < 1e-4 * float(ref.abs().max())


def test_conv_add_in_place_writes_into_the_residual_and_equals_the_fresh_one():
    from rsadapt.nn import fastpath

    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(1, 8, 12, 10, generator=gen).contiguous(memory_format=torch.channels_last)
    w = torch.randn(8, 8, 3, 3, generator=gen).contiguous(memory_format=torch.channels_last)
    b = torch.randn(8, generator=gen)
    add = torch.randn(1, 8, 12, 10, generator=gen).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        ref = torch.nn.functional.conv2d(x, w, b, 1, 1) + add
        fresh = fastpath.conv_add(x, add, w, b, [1, 1], [1, 1], [1, 1], 1)
        target = add.clone()
        got = fastpath.conv_add_(x, target, w, b, [1, 1], [1, 1], [1, 1], 1)
        assert got.data_ptr() == target.data_ptr()  # no new buffer
        assert torch.equal(got, fresh) and float((got - ref).abs().max()) < 1e-4
        with pytest.raises(ValueError, match="channels-last"):
            fastpath.conv_add_(x, add.contiguous(), w, b, [1, 1], [1, 1], [1, 1], 1)


@pytest.mark.parametrize("dilation", [1, 4])
def test_stereonet_block_reusing_buffers_equals_the_plain_block(dilation, monkeypatch):
    """StereoNet's residual blocks at inference: the output written into the input's buffer and the first
    conv into a reused pool buffer give exactly what fresh buffers give, and leave the train path alone."""
    from rsadapt.nn.fastpath import BufferPool
    from rsadapt_stereonet.blocks import ResidualBlock, inference_pool

    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    monkeypatch.setattr(BufferPool, "MIN_BYTES", 0)  # pool every map, however small
    torch.manual_seed(0)
    block = ResidualBlock(8, dilation)
    for bn in (block.conv1[1], block.conv2[1]):
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
    block.eval()
    x = torch.randn(1, 8, 20, 24).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        plain = block(x.clone())
        pool = inference_pool(x)
        assert pool is not None
        pool.zeros(x.shape, x).fill_(7.0)  # whatever the buffer held before is cleared
        mine = x.clone()
        got = block(mine, consume=True, pool=pool)
        assert got.data_ptr() == mine.data_ptr()
        assert torch.equal(got, plain)
    assert inference_pool(x) is None  # autograd on: no pool
    block.train()
    y = x.clone().requires_grad_(True)
    out = block(y, consume=True, pool=BufferPool())
    assert out.data_ptr() != y.data_ptr()
    out.sum().backward()
    assert y.grad is not None


def test_buffer_pool_hands_out_one_zeroed_buffer_per_shape_and_leaves_small_maps_alone():
    from rsadapt.nn.fastpath import BufferPool

    pool = BufferPool()
    like = torch.empty(1)
    big = (1, 32, 512, 512)  # exactly 32 MiB of float32
    a = pool.zeros(big, like)
    assert a.is_contiguous(memory_format=torch.channels_last) and not a.any()
    a.fill_(3.0)
    b = pool.zeros(big, like)
    assert b.data_ptr() == a.data_ptr() and not b.any()
    assert pool.zeros((1, 32, 512, 511), like) is None
    assert pool.zeros((1, 8, 16, 512, 512), like).is_contiguous(memory_format=torch.channels_last_3d)
    assert pool.worth(a) and not pool.worth(torch.empty(10))


@pytest.mark.parametrize("arch", ["dsmnet_tiny", "dsmnet"])
def test_dsmnet_buffer_reuse_at_inference_equals_the_layer_by_layer_forward(arch, monkeypatch):
    """With every map pooled (the size gate at 0), DSMNet's in-place inference (reused buffers, outputs
    summed into consumed inputs) predicts what the plain autograd forward predicts, and leaves the
    caller's tensors alone."""
    import rsadapt
    from rsadapt.nn.fastpath import BufferPool
    from rsadapt_dsmnet import blocks

    if not torch.backends.mkldnn.is_available():
        pytest.skip("this PyTorch build has no oneDNN")
    torch.manual_seed(3)
    model = rsadapt.create_model(arch).eval()
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.3, 0.3)
            m.running_var.uniform_(0.5, 1.5)
    left, right = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    keep = left.clone(), right.clone()
    ref = model(left, right).disparity.detach()  # autograd on: layer by layer, no pool
    with torch.inference_mode():
        fresh = model(left, right).disparity  # the fast path, fresh buffers (these maps are small)
    monkeypatch.setattr(BufferPool, "MIN_BYTES", 0)
    with torch.inference_mode():
        got = model(left, right).disparity
    assert torch.equal(left, keep[0]) and torch.equal(right, keep[1])
    assert float((got - fresh).abs().max()) <= 1e-5  # summing into a zeroed buffer is exact
    # against the layers, float reordering only (random weights make the cost volume's softmax touchy)
    assert float((got - ref).abs().max()) < 1e-3 * float(ref.abs().max())
    # the pooled blocks never write into the caller's map
    res = blocks.res_blocks(8, 3).eval()
    x = torch.rand(1, 8, 16, 16).contiguous(memory_format=torch.channels_last)
    before = x.clone()
    with torch.inference_mode():
        res(x)
    assert torch.equal(x, before)
