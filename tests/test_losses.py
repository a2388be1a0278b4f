"""Losses on real data: unsupervised recovery of a known signed field, census robustness, occlusion
masks and the consistency criterion on Cones, supervised masking, PAM terms."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import rsadapt
from rsadapt.errors import RsadaptError
from rsadapt.losses import (build_loss, consistency_error, dataset_consistency_error, occlusion_mask,
                            warp_left_to_right, warp_right_to_left)
from rsadapt.losses.attention import pam_cycle, pam_photometric, pam_smoothness
from rsadapt.losses.photometric import census_distance, gradient_distance, shift_rows, unit_scale
from rsadapt.types import ScalePrediction, StereoOutput

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
US3D_LEFT = SHARED / "data" / "us3d-jax" / "left" / "JAX_072_011_022_LEFT_RGB.tif"
CONES = SHARED / "data" / "middlebury-cones"


def us3d_crop(y=300, x=400, h=64, w=80) -> torch.Tensor:
    if not US3D_LEFT.is_file():
        pytest.skip(f"shared US3D data not found at {US3D_LEFT}")
    import tifffile

    image = tifffile.imread(US3D_LEFT)[y:y + h, x:x + w].astype(np.float32)
    return torch.from_numpy(image).permute(2, 0, 1)[None].contiguous()


def synthetic_pair(left: torch.Tensor):
    """Right view rendered from the real left crop by a smooth signed right-view field d_r ∈ [−4.5, 1.5]
    (R(u) = L(u + d_r(u))); the exact left field solves d_l(x) = d_r(x − d_l(x))."""
    h, w = left.shape[-2:]
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    d_right = (-1.5 + 3 * torch.sin(2 * np.pi * xx / 70) * torch.cos(2 * np.pi * yy / 90))[None, None]
    right, _ = warp_left_to_right(left, d_right)
    d_left = torch.zeros_like(d_right)
    for _ in range(50):
        d_left, _ = warp_right_to_left(d_right, d_left)
    return right, d_left, d_right


class DisparityField(nn.Module):
    """No network: one free disparity per pixel and view, exposed at 1/4, 1/2 and full resolution."""

    disp_range = (-8, 8)

    def __init__(self, h, w):
        super().__init__()
        self.left_field = nn.Parameter(torch.zeros(1, 1, h, w))
        self.right_field = nn.Parameter(torch.zeros(1, 1, h, w))

    @staticmethod
    def _output(d):
        scales = [ScalePrediction(F.avg_pool2d(d, k), k, f"1/{k}") for k in (4, 2)]
        return StereoOutput(d, scales + [ScalePrediction(d, 1, "1/1")])

    def forward(self, left, right):
        return self._output(self.left_field)

    def predict_right(self, left, right):
        return self._output(self.right_field)


def _optimise_field(left, right, steps=80, **cfg):
    field = DisparityField(*left.shape[-2:])
    loss = build_loss("unsupervised", **cfg)
    opt = torch.optim.Adam(field.parameters(), lr=0.1)
    for _ in range(steps):
        opt.zero_grad()
        loss(field, {"left": left, "right": right}).total.backward()
        opt.step()
    return field.left_field.detach()


def _textured(image):
    gray = image.mean(dim=1, keepdim=True)
    return F.pad((gray[..., 2:] - gray[..., :-2]).abs(), (1, 1))[0, 0] > 8


def test_unsupervised_loss_recovers_known_signed_field():
    left = us3d_crop()
    right, d_left, _ = synthetic_pair(left)
    textured = _textured(left)
    assert (d_left.abs() > 0.5).float().mean() > 0.5 and d_left.min() < -3  # a real, signed target
    zero_epe = d_left[0, 0][textured].abs().mean()
    epe = (_optimise_field(left, right) - d_left)[0, 0][textured].abs().mean()
    assert epe < 0.5 < zero_epe


def test_unsupervised_loss_converges_under_gain_and_gamma_change():
    left = us3d_crop()
    right, d_left, _ = synthetic_pair(left)
    right = 255 * 1.2 * (right / 255).clamp(0, 1) ** 1.2  # 20% gain, gamma 1.2 on one view
    epe = (_optimise_field(left, right) - d_left)[0, 0][_textured(left)].abs().mean()
    assert epe < 0.5


def test_vertical_candidates_recover_the_field_of_a_misregistered_pair():
    """A real crop whose right view also sits 2 rows lower (the residual vertical offset of real epipolar
    pairs): the per-pixel minimum over candidate alignments recovers the field, one alignment does not;
    on a registered pair the same candidates cost accuracy (oriented texture: a row shift can stand in
    for a disparity), which is why they are off by default."""
    left = us3d_crop(h=72)
    right, d_left, _ = synthetic_pair(left)
    misregistered = shift_rows(right, 2.0)
    inner = _textured(left)
    inner[:4], inner[-4:] = False, False
    candidates = [-2, -1, 0, 1, 2]
    one = (_optimise_field(left, misregistered) - d_left)[0, 0][inner].abs().mean()
    several = (_optimise_field(left, misregistered, vshifts=candidates) - d_left)[0, 0][inner].abs().mean()
    registered = (_optimise_field(left, right) - d_left)[0, 0][inner].abs().mean()
    registered_several = (_optimise_field(left, right, vshifts=candidates) - d_left)[0, 0][inner].abs().mean()
    assert several < 0.4 < 1.5 < one
    assert registered < 0.3 < registered_several


def test_shift_rows_and_gradient_distance():
    image = torch.arange(5.0).view(1, 1, 5, 1).repeat(1, 2, 1, 3)
    assert torch.equal(shift_rows(image, 1.0)[0, 0, :, 0], torch.tensor([0.0, 0.0, 1.0, 2.0, 3.0]))
    assert torch.equal(shift_rows(image, -2.0)[0, 0, :, 0], torch.tensor([2.0, 3.0, 4.0, 4.0, 4.0]))
    assert torch.allclose(shift_rows(image, 0.5)[0, 0, 1:, 0], torch.tensor([0.5, 1.5, 2.5, 3.5]))
    crop = us3d_crop() / 255
    assert float(gradient_distance(crop, crop + 0.1).abs().max()) < 1e-6  # blind to a brightness offset
    moved = torch.roll(crop, 2, dims=-1)
    assert float(gradient_distance(crop, moved)[..., 4:-4].mean()) > 0.01


@pytest.mark.parametrize("cfg,needle", [({"vshifts": []}, "vshifts"), ({"vshifts": [0, 40]}, "vshifts"),
                                        ({"vshifts": "0"}, "vshifts"), ({"gradient": -1}, "gradient"),
                                        ({"census": True}, "census")])
def test_unsupervised_loss_refuses_bad_robust_options(cfg, needle):
    with pytest.raises(RsadaptError, match=needle) as err:
        build_loss("unsupervised", **cfg)
    assert "\n" not in str(err.value)


def test_census_stays_low_at_true_disparity_under_radiometric_change():
    left = us3d_crop()
    right, d_left, _ = synthetic_pair(left)
    changed = 255 * 1.2 * (right / 255).clamp(0, 1) ** 1.2
    scores = {}
    for name, r in (("same", right), ("changed", changed)):
        l01, r01 = unit_scale(left, r)
        recon, _ = warp_right_to_left(r01, d_left)
        zero, _ = warp_right_to_left(r01, torch.zeros_like(d_left))
        inner = (..., slice(8, -8), slice(8, -8))
        scores[name] = (census_distance(l01, recon)[inner].mean(), (l01 - recon).abs()[inner].mean(),
                        census_distance(l01, zero)[inner].mean())
    census_same, l1_same, _ = scores["same"]
    census_changed, l1_changed, census_wrong = scores["changed"]
    assert l1_changed > 3 * l1_same  # the photometric L1 is fooled by the change…
    assert census_changed < 1.5 * census_same  # …census barely moves
    assert census_changed < 0.5 * census_wrong  # and still separates true from wrong disparity


def _cones():
    if not CONES.is_dir():
        pytest.skip(f"shared Middlebury Cones not found at {CONES}")
    import cv2
    import tifffile

    def disp(name):
        d = tifffile.imread(CONES / name).astype(np.float32)
        return torch.from_numpy(np.where(d == 0, np.nan, d))[None, None]  # nodata 0

    visible = cv2.imread(str(CONES / "Occlusion_LEFT.png"), cv2.IMREAD_GRAYSCALE) > 0
    return disp("Cones_LEFT_GT.tif"), disp("Cones_RIGHT_GT.tif"), torch.from_numpy(visible)


def test_occlusion_mask_from_true_disparities_matches_cones_reference():
    d_left, d_right, visible = _cones()
    occluded = occlusion_mask(d_left, d_right, tau=1.0)[0, 0]  # full resolution, finest τ
    reference = ~visible
    iou = (occluded & reference).sum() / (occluded | reference).sum()
    assert iou >= 0.7


def test_consistency_error_near_zero_for_true_pair_and_grows_with_noise():
    d_left, d_right, visible = _cones()
    visible_right = ~occlusion_mask(d_right.flip(-1), d_left.flip(-1), 1.0).flip(-1)
    valid = (visible[None, None], visible_right)
    truth = float(consistency_error(d_left, d_right, valid))
    assert truth < 0.3
    gen = torch.Generator().manual_seed(0)
    values = [truth]
    for sigma in (0.5, 1.0, 2.0, 4.0):
        noisy_l = d_left + sigma * torch.randn(d_left.shape, generator=gen)
        noisy_r = d_right + sigma * torch.randn(d_right.shape, generator=gen)
        values.append(float(consistency_error(noisy_l, noisy_r, valid)))
    assert all(b > a for a, b in zip(values, values[1:])), values
    assert values[-1] > 10 * truth


class ConstantShift(nn.Module):
    """Predicts one disparity everywhere (both views, by the mirror convention the same value)."""

    def __init__(self, value):
        super().__init__()
        self.value, self.disp_range = value, (-8, 8)

    def forward(self, left, right):
        return StereoOutput(torch.full_like(left[:, :1], self.value))

    def predict_right(self, left, right):
        return self.forward(left, right)


def test_dataset_consistency_error_reads_no_ground_truth():
    image = us3d_crop(h=48, w=64)
    samples = [{"left": image[0], "right": image[0]}, {"left": image[0] * 0.5, "right": image[0] * 0.5}]
    assert dataset_consistency_error(ConstantShift(-3.0), samples) == pytest.approx(0.0, abs=1e-5)
    # a left/right disagreement of 2 px on each view: CE = 2 + 2
    class Disagree(ConstantShift):
        def predict_right(self, left, right):
            return StereoOutput(torch.full_like(left[:, :1], self.value + 2))
    assert dataset_consistency_error(Disagree(-3.0), samples, max_samples=1) == pytest.approx(4.0, abs=1e-4)


class Fixed(nn.Module):
    """Returns given multiscale predictions (a stand-in for a network in the supervised tests)."""

    def __init__(self, preds, disp_range=(-8, 8)):
        super().__init__()
        self.preds, self.disp_range = preds, disp_range

    def forward(self, left, right):
        return StereoOutput(self.preds[-1].disparity, self.preds)


def _batch(gt):
    b, _, h, w = gt.shape
    return {"left": torch.ones(b, 3, h, w), "right": torch.ones(b, 3, h, w), "disp": gt,
            "valid": torch.isfinite(gt)}


def test_supervised_masks_nodata_and_range_and_weights_scales():
    gt = torch.full((1, 1, 8, 8), -2.0)
    gt[..., :4] = float("nan")  # nodata
    gt[..., 0, 4:] = 20.0  # outside [-8, 8)
    fine = torch.full((1, 1, 8, 8), -1.0, requires_grad=True)  # |err| = 1 on valid pixels
    coarse = torch.full((1, 1, 4, 4), -4.0, requires_grad=True)  # |err| = 2
    model = Fixed([ScalePrediction(coarse, 2, "c"), ScalePrediction(fine, 1, "f")])
    res = build_loss("supervised", weights=[0.5, 2.0])(model, _batch(gt))
    assert res.terms["sl1.f"] == pytest.approx(0.5)  # smooth-L1(1) = 0.5, out-of-range row ignored
    assert res.terms["sl1.c"] == pytest.approx(1.5)  # smooth-L1(2) = 1.5, values not rescaled
    assert float(res.total.detach()) == pytest.approx(0.5 * 1.5 + 2.0 * 0.5)
    res.total.backward()
    assert fine.grad[..., :4].abs().sum() == 0 and fine.grad[..., 1:, 4:].abs().sum() > 0


def test_supervised_empty_mask_is_zero_with_grad_and_errors_are_one_line():
    pred = torch.zeros(1, 1, 8, 8, requires_grad=True)
    res = build_loss("supervised")(Fixed([ScalePrediction(pred, 1, "f")]), _batch(torch.full((1, 1, 8, 8), float("nan"))))
    assert float(res.total.detach()) == 0.0 and res.total.grad_fn is not None
    res.total.backward()
    assert torch.isfinite(pred.grad).all()
    with pytest.raises(RsadaptError, match="unknown option 'gamma'"):
        build_loss("supervised", gamma=1)
    with pytest.raises(RsadaptError, match="unknown training manner"):
        build_loss("contrastive")


def test_supervised_default_weights_come_from_registry():
    assert "hmsmnet_tiny" in rsadapt.list_models(), "hmsmnet plugin not registered"
    preds = [ScalePrediction(torch.zeros(1, 1, 8 // k, 8 // k, requires_grad=True), k, f"s{k}") for k in (8, 4, 2, 1)]
    gt = torch.full((1, 1, 8, 8), 1.0)  # smooth-L1(1) = 0.5 at every scale
    res = build_loss("supervised", arch="hmsmnet_tiny")(Fixed(preds), _batch(gt))
    assert float(res.total.detach()) == pytest.approx(0.5 * (0.5 + 0.7 + 1.0 + 0.6))
    with pytest.raises(RsadaptError, match="4 scale weights"):
        build_loss("supervised", arch="hmsmnet_tiny")(Fixed(preds[:3]), _batch(gt))


def _shift_attention(w, d, b=1, h=4):
    """att_left_to_right one-hot at x' = x − d, att_right_to_left its transpose."""
    eye = torch.zeros(w, w)
    for x in range(w):
        if 0 <= x - d < w:
            eye[x, x - d] = 1.0
    lr = eye.expand(b, h, w, w).clone()
    return lr, lr.transpose(-1, -2).clone()


def test_pam_terms_vanish_at_true_shift_only():
    image = us3d_crop(h=8, w=40)
    image = image / image.max()
    left, right = image[..., 4:36], image[..., 1:33]  # R(u) = L(u − 3): L(x) = R(x + 3), d = −3
    true_lr, true_rl = _shift_attention(32, -3, h=8)
    wrong_lr, wrong_rl = _shift_attention(32, 0, h=8)
    # left pixel x is rebuilt from right x + 3 (valid for x < 29), right u from left u − 3 (u ≥ 3)
    v_left = torch.ones(1, 1, 8, 32)
    v_left[..., -3:] = 0
    v_right = torch.ones(1, 1, 8, 32)
    v_right[..., :3] = 0
    true = pam_photometric(true_lr, true_rl, left, right, v_left, v_right)
    wrong = pam_photometric(wrong_lr, wrong_rl, left, right, v_left, v_right)
    assert true < 1e-6 and wrong > 0.05
    cycle = true_lr @ true_rl
    assert pam_cycle(cycle, v_left) < 1e-6 and pam_cycle(cycle, torch.ones_like(v_left)) > 0
    assert pam_smoothness(true_lr) < pam_smoothness(torch.rand_like(true_lr))


def test_attention_loss_on_pasmnet_backpropagates_every_term():
    assert "pasmnet_tiny" in rsadapt.list_models(), "pasmnet plugin not registered"
    left = us3d_crop(h=32, w=64)
    right = us3d_crop(y=300, x=403, h=32, w=64)
    model = rsadapt.adapt(rsadapt.create_model("pasmnet_tiny", disp_range=(-8, 8)), normalization="image").train()
    res = build_loss("unsupervised_attention")(model, {"left": left, "right": right})
    assert all(np.isfinite(v) and v > 0 for v in res.terms.values()), res.terms
    res.total.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert sum(g is not None and g.abs().sum() > 0 for g in grads) > 0.8 * len(grads)
    with pytest.raises(RsadaptError, match="extras"):
        build_loss("unsupervised_attention")(DisparityField(32, 64), {"left": left, "right": right})
