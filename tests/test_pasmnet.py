"""PASMNet plugin: reference layout, signed attention bands, outputs, sizes, the validity fill. The contracts
every network keeps (bad inputs, band adaptation, odd sizes, learning a known shift) are in test_models_registry."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import rsadapt
from rsadapt_pasmnet import LOSS_WEIGHTS, VARIANTS
from rsadapt_pasmnet.attention import band_mask, close_invalid, fill_invalid, stage_band
from rsadapt_pasmnet.model import PASMNet

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
REFERENCE = SHARED / "reference" / "pasmnet_state_dict_shapes.json"
RANGE = (-12, 8)


def pasmnet(**kwargs):
    return rsadapt.create_model("pasmnet", **kwargs)


def pasmnet_tiny(**kwargs):
    return rsadapt.create_model("pasmnet_tiny", **kwargs)


def _pair(h=64, w=128, c=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, c, h, w, generator=g), torch.randn(2, c, h, w, generator=g)


def test_state_dict_matches_authors_layout():
    if not REFERENCE.exists():
        pytest.skip(f"reference layout not available: {REFERENCE}")
    reference = json.loads(REFERENCE.read_text())
    sd = pasmnet().state_dict()
    assert list(sd) == list(reference)
    assert {k: list(v.shape) for k, v in sd.items()} == reference
    assert sum(math.prod(s) for k, s in reference.items() if "running" not in k and "num_batches" not in k) \
        == sum(p.numel() for p in pasmnet().parameters()) == 7_818_432
    assert all(v.is_contiguous() for v in sd.values())  # safetensors-ready despite channels-last storage


def test_registry_lists_variants_with_loss_weights():
    names = rsadapt.list_models("pasmnet*")
    assert names == ["pasmnet", "pasmnet_lite", "pasmnet_tiny"]
    entry = rsadapt.model_entry("pasmnet_tiny")
    assert entry.capabilities.signed_range and entry.capabilities.divisor == 16
    assert entry.loss_weights == LOSS_WEIGHTS
    model = rsadapt.create_model("pasmnet_tiny", disp_range=RANGE, in_chans=1)
    assert model.disp_range == RANGE and model.in_chans == 1


def test_stage_band_definition():
    # [ceil(dmin/s), ceil(dmax/s)): the stage candidates whose full-resolution value is in the range
    assert stage_band((-12, 8), 1) == (-12, 8)
    assert stage_band((-12, 8), 4) == (-3, 2)
    assert stage_band((-12, 8), 16) == (0, 1)
    assert stage_band((0, 192), 4) == (0, 48)  # the authors' max_disp // 4
    assert stage_band((1, 10), 16) == (0, 1)   # narrower than a stage pixel: the candidate below it
    assert stage_band(None, 4) is None
    mask = band_mask(10, (-3, 3), torch.device("cpu"))
    x, xr = torch.meshgrid(torch.arange(10), torch.arange(10), indexing="ij")
    d = x - xr
    assert torch.equal(mask[0, 0, 0], (d >= -3) & (d < 3))
    assert torch.equal(mask[1, 0, 0], mask[0, 0, 0].t())


def test_train_forward_backward_outputs_and_bands():
    torch.manual_seed(0)
    model = pasmnet_tiny(disp_range=RANGE).train()
    left, right = _pair()
    out = model(left, right)
    assert out.disparity.shape == (2, 1, 64, 128)
    assert [(p.scale, p.name, tuple(p.disparity.shape)) for p in out.multiscale] == [
        (16, "stage1", (2, 1, 4, 8)), (8, "stage2", (2, 1, 8, 16)), (4, "stage3", (2, 1, 16, 32)),
        (1, "final", (2, 1, 64, 128))]
    assert len(out.multiscale) == len(LOSS_WEIGHTS)
    assert set(out.extras) == {"att", "att_cycle", "valid_mask", "confidence", "padded_size", "bands"}
    assert out.extras["padded_size"] == (64, 128)
    for i, s in enumerate((16, 8, 4)):
        h, w = 64 // s, 128 // s
        att_lr, att_rl = out.extras["att"][i]
        cyc_l, cyc_r = out.extras["att_cycle"][i]
        val_l, val_r = out.extras["valid_mask"][i]
        for t in (att_lr, att_rl, cyc_l, cyc_r):
            assert t.shape == (2, h, w, w) and torch.isfinite(t).all()
        for v in (val_l, val_r):
            assert v.shape == (2, 1, h, w) and set(v.unique().tolist()) <= {0.0, 1.0} and not v.requires_grad
        lo, hi = stage_band(RANGE, s)
        assert out.extras["bands"][i] == (lo, hi)
        x = torch.arange(w)
        d = x.view(-1, 1) - x.view(1, -1)                      # d[x, x'] = x − x'
        outside = (d < lo) | (d >= hi)
        assert (att_lr[..., outside] == 0).all()                # left rows: x − x' ∉ [lo, hi) → 0
        assert (att_rl[..., outside.t()] == 0).all()            # right rows x', left cols x
        rows_lr = (~outside).any(-1)                            # rows whose band meets the image
        rows_rl = (~outside.t()).any(-1)
        assert rows_lr.sum() > w // 2 and rows_rl.sum() > w // 2
        assert torch.allclose(att_lr.sum(-1)[..., rows_lr], torch.ones(()), atol=1e-5)
        assert torch.allclose(att_rl.sum(-1)[..., rows_rl], torch.ones(()), atol=1e-5)
        assert torch.allclose(cyc_l, att_lr @ att_rl)
        # stage disparities are in full-resolution px, inside the band scaled back
        disp = out.multiscale[i].disparity
        assert disp.min() >= lo * s - 1e-4 and disp.max() <= (hi - 1) * s + 1e-4
    assert torch.isfinite(out.disparity).all()
    loss = sum(wt * p.disparity.abs().mean() for wt, p in zip(LOSS_WEIGHTS, out.multiscale))
    loss = loss + sum(a.mean() + b.mean() for a, b in out.extras["att_cycle"])
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    zero = [n for n, p in model.named_parameters() if p.grad.abs().sum() == 0]
    assert not zero, zero


def test_eval_fields_odd_size_and_unlimited_range():
    model = pasmnet_tiny(disp_range=RANGE).eval()
    left, right = _pair(70, 130)
    with torch.inference_mode():
        out = model(left, right)
        assert out.disparity.shape == (2, 1, 70, 130) and torch.isfinite(out.disparity).all()
        assert out.multiscale == [] and out.extras["confidence"].shape == (2, 1, 70, 130)
        assert out.disparity.min() >= RANGE[0] - 1e-3 and out.disparity.max() <= RANGE[1] + 1e-3
        free = PASMNet(disp_range=None, **VARIANTS["pasmnet_tiny"][1]).eval()  # an unlimited band
        assert free(left, right).disparity.shape == (2, 1, 70, 130)
    model.train()
    out = model(left, right)
    assert out.extras["padded_size"] == (80, 144)
    assert [tuple(p.disparity.shape[-2:]) for p in out.multiscale] == [(5, 9), (9, 17), (18, 33), (70, 130)]


def _naive_sweeps(disp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The original's partial-convolution fill, pixel by pixel: a left-to-right sweep, then right to
    left, each newly reached pixel taking its neighbour's value / (1 + 1e-4)."""
    out, ok = disp.clone() * valid, valid.clone() > 0.5
    for step in (-1, 1):  # source on the left, then on the right
        changed = True
        while changed:
            reached = ok.clone()
            for x in range(disp.shape[-1]):
                src = x + step
                if 0 <= src < disp.shape[-1]:
                    new = ~ok[..., x] & ok[..., src]
                    out[..., x] = torch.where(new, out[..., src] / (1.0 + 1e-4), out[..., x])
                    reached[..., x] |= new
            changed = bool((reached != ok).any())
            ok = reached
    return torch.where(valid > 0.5, disp, out)


def test_fill_invalid_matches_row_sweeps():
    disp = torch.tensor([[[[1., 2., 3., 4., 5., 6.], [1., 2., 3., 4., 5., 6.], [7., 7., 7., 7., 7., 7.]]]])
    valid = torch.tensor([[[[0., 1., 0., 0., 1., 0.], [0., 0., 0., 0., 0., 1.], [0., 0., 0., 0., 0., 0.]]]])
    d = 1.0 + 1e-4
    expected = torch.tensor([[[[2 / d, 2., 2 / d, 2 / d ** 2, 5., 5 / d], [6 / d ** k for k in (5, 4, 3, 2, 1, 0)],
                               [0., 0., 0., 0., 0., 0.]]]])
    assert torch.allclose(fill_invalid(disp, valid), expected, rtol=1e-6, atol=0)
    g = torch.Generator().manual_seed(3)
    disp, valid = torch.rand(2, 1, 5, 40, generator=g) * 50, (torch.rand(2, 1, 5, 40, generator=g) > 0.7).float()
    assert torch.allclose(fill_invalid(disp, valid), _naive_sweeps(disp, valid), rtol=1e-5, atol=0)


def _naive_closing(mask: torch.Tensor, radius: int = 3) -> torch.Tensor:
    """Reference closing by definition: dilation (outside = not set), erosion (outside = set)."""
    h, w = mask.shape
    offsets = [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)
               if dy * dy + dx * dx <= radius * radius]
    inside = lambda y, x: 0 <= y < h and 0 <= x < w  # noqa: E731
    dilated = torch.tensor([[any(inside(y + dy, x + dx) and bool(mask[y + dy, x + dx]) for dy, dx in offsets)
                             for x in range(w)] for y in range(h)])
    return torch.tensor([[all(not inside(y + dy, x + dx) or bool(dilated[y + dy, x + dx]) for dy, dx in offsets)
                          for x in range(w)] for y in range(h)])


def test_close_invalid_matches_definition():
    g = torch.Generator().manual_seed(5)
    invalid = (torch.rand(1, 1, 14, 17, generator=g) > 0.8).float()
    invalid[0, 0, 3:9, 0:4] = 1                                  # a block on the border stays invalid
    closed = close_invalid(invalid)
    assert torch.equal(closed[0, 0] > 0.5, _naive_closing(invalid[0, 0] > 0.5))
    assert closed.sum() > invalid.sum() and closed[0, 0, 3:9, 0:4].all()
