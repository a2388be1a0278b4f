"""Every registered architecture, through its ``*_tiny`` variant: the StereoOutput contract on a signed
(or, for positive-only networks, a positive) range, gradients, train/eval outputs.

A network whose parameters cannot receive a gradient by design (e.g. a reproduced defect of the
original) lists their names in ``model.nondifferentiable_parameters``.
"""
from __future__ import annotations

import math

import pytest
import torch

import rsadapt
from rsadapt.errors import RsadaptError

VARIANT_SUFFIXES = ("_lite", "_tiny")
H, W = 64, 128


def family_of(name: str) -> str:
    for suffix in VARIANT_SUFFIXES:
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


# families of the plugins loaded through entry points (tests may register helper networks directly)
_PLUGINS = {p.name for p in rsadapt.list_plugins() if p.status == "loaded"}
FAMILIES = sorted({family_of(n) for n in rsadapt.list_models() if rsadapt.model_entry(n).plugin in _PLUGINS})


def tiny_or_skip(family: str) -> str:
    tiny = f"{family}_tiny"
    if not rsadapt.is_model(tiny):
        pytest.skip(f"{family!r} registers no {tiny!r} variant")
    return tiny


def range_for(caps) -> tuple[int, int]:
    """A signed range (positive for positive-only networks) on the network's range grid."""
    step = max(16, caps.range_divisor)
    step = caps.range_divisor * math.ceil(step / caps.range_divisor)
    return (-step, step) if caps.signed_range else (0, 2 * step)


def bands_for(caps) -> int:
    return 3 if caps.band_counts is None or 3 in caps.band_counts else caps.band_counts[0]


def tensors_in(obj):
    if torch.is_tensor(obj):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from tensors_in(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from tensors_in(v)


def check_prediction(p, batch: int) -> None:
    assert isinstance(p, rsadapt.ScalePrediction)
    assert isinstance(p.scale, int) and p.scale >= 1 and isinstance(p.name, str) and p.name
    b, c, h, w = p.disparity.shape
    assert (b, c) == (batch, 1)
    assert abs(h - H / p.scale) <= 1 and abs(w - W / p.scale) <= 1, (p.name, p.scale, (h, w))
    assert torch.isfinite(p.disparity).all(), p.name


@pytest.mark.parametrize("family", FAMILIES)
def test_tiny_forward_backward_contract(family):
    name = tiny_or_skip(family)
    entry = rsadapt.model_entry(name)
    caps = entry.capabilities
    dmin, dmax = range_for(caps)
    in_chans = bands_for(caps)
    torch.manual_seed(0)
    model = rsadapt.create_model(name, disp_range=(dmin, dmax), in_chans=in_chans)
    assert model.in_chans == in_chans
    lo, hi = model.disp_range
    assert lo <= dmin and hi >= dmax, f"model range {model.disp_range} does not cover {(dmin, dmax)}"
    batch = 2  # BatchNorm on the coarsest maps needs more than one value per channel
    left, right = torch.randn(batch, in_chans, H, W), torch.randn(batch, in_chans, H, W)

    ran: set[int] = set()
    hooks = [m.register_forward_hook(lambda mod, i, o: ran.add(id(mod))) for m in model.modules()]
    model.train()
    out = model(left, right)
    for h in hooks:
        h.remove()
    assert isinstance(out, rsadapt.StereoOutput) and isinstance(out.extras, dict)
    assert out.disparity.shape == (batch, 1, H, W)
    assert torch.isfinite(out.disparity).all()
    assert out.multiscale, "train mode must return the predictions the losses use"
    if entry.loss_weights is not None:
        assert len(out.multiscale) == len(entry.loss_weights)
    for p in out.multiscale:
        check_prediction(p, batch)
    for t in tensors_in(out.extras):
        if t.is_floating_point():
            assert not torch.isnan(t).any(), "NaN in extras"

    loss = out.disparity.mean() + sum(p.disparity.mean() for p in out.multiscale)
    for t in tensors_in(out.extras):
        if t.is_floating_point() and t.requires_grad:
            loss = loss + torch.where(torch.isfinite(t), t, torch.zeros_like(t)).mean()
    loss.backward()
    exempt = set(getattr(model, "nondifferentiable_parameters", ()))
    missing, nonfinite = [], []
    for mod_name, mod in model.named_modules():
        if id(mod) not in ran:
            continue
        for p_name, param in mod.named_parameters(recurse=False):
            full = f"{mod_name}.{p_name}" if mod_name else p_name
            if not param.requires_grad or full in exempt:
                continue
            if param.grad is None:
                missing.append(full)
            elif not torch.isfinite(param.grad).all():
                nonfinite.append(full)
    assert not missing, f"parameters that took part got no gradient: {missing[:8]}"
    assert not nonfinite, f"non-finite gradients: {nonfinite[:8]}"
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())

    model.eval()
    with torch.inference_mode():
        pred = model(left, right)
    assert isinstance(pred, rsadapt.StereoOutput)
    assert pred.disparity.shape == (batch, 1, H, W) and torch.isfinite(pred.disparity).all()
    for p in pred.multiscale:
        check_prediction(p, batch)


@pytest.mark.parametrize("family", FAMILIES)
def test_positive_only_archs_reject_signed_ranges(family):
    name = tiny_or_skip(family)
    caps = rsadapt.model_entry(name).capabilities
    if caps.signed_range:
        model = rsadapt.create_model(name, disp_range=(-16, 16))
        assert model.disp_range[0] <= -16
    else:
        with pytest.raises(RsadaptError):
            rsadapt.create_model(name, disp_range=(-16, 16))


@pytest.mark.parametrize("family", FAMILIES)
def test_variants_share_capabilities_and_loss_weights(family):
    entries = [rsadapt.model_entry(n) for n in rsadapt.list_models(f"{family}*") if family_of(n) == family]
    assert entries
    assert len({e.capabilities.signed_range for e in entries}) == 1
    assert len({e.loss_weights for e in entries}) == 1
