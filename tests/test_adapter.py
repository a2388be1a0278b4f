"""The satellite adapter: signed ranges (native and shift), mirror trick, normalisation, statistics."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import rsadapt
from rsadapt.adapter import SatelliteModel, Stats, adapt, compute_stats, shift_columns
from rsadapt.errors import RsadaptError
from rsadapt.losses import build_loss
from rsadapt.plugins import get_host
from rsadapt.registry import Capabilities

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
US3D = SHARED / "data" / "us3d-jax"
TILE = "JAX_072_011_022"


def us3d_left(tile: str = TILE) -> torch.Tensor:
    """C×H×W float32 raw left image of a shared US3D tile (skips when the shared data is absent)."""
    path = US3D / "left" / f"{tile}_LEFT_RGB.tif"
    if not path.is_file():
        pytest.skip(f"shared US3D data not found at {path}")
    import tifffile

    return torch.from_numpy(tifffile.imread(path).astype(np.float32)).permute(2, 0, 1).contiguous()


def shifted_pair(image: torch.Tensor, y: int, x: int, size: int, d: int):
    """(left, right) crops where every left pixel has disparity d: R(u) = L(u + d)."""
    left = image[:, y:y + size, x:x + size]
    right = image[:, y:y + size, x + d:x + d + size]
    return left, right


class BlockMatcher(nn.Module):
    """Winner-take-all SAD block matching over integer candidates of ``disp_range`` — an exact
    reference network (no learning) for testing the range strategies."""

    def __init__(self, disp_range, in_chans=3, radius=2, signed=True):
        super().__init__()
        if not signed and disp_range[0] < 0:
            raise RsadaptError(f"testbm_positive: positive ranges only, got {disp_range}")
        self.disp_range, self.in_chans, self.radius = tuple(disp_range), in_chans, radius
        self.gain = nn.Parameter(torch.ones(()))

    def forward(self, left, right):
        dmin, dmax = self.disp_range
        costs = []
        for d in range(dmin, dmax):
            diff = (left - shift_columns(right, -d)).abs().mean(dim=1, keepdim=True)
            costs.append(F.avg_pool2d(diff, 2 * self.radius + 1, 1, self.radius, count_include_pad=False))
        best = torch.stack(costs, 0).argmin(dim=0).float() + dmin
        return rsadapt.StereoOutput(best * self.gain)


def _register_block_matchers():
    models = get_host().models
    if "testbm_signed" not in models:
        models.register("testbm_signed", lambda disp_range, in_chans, **kw: BlockMatcher(disp_range, in_chans),
                        capabilities=Capabilities(signed_range=True), plugin="tests")
        models.register("testbm_positive",
                        lambda disp_range, in_chans, **kw: BlockMatcher(disp_range, in_chans, signed=False),
                        capabilities=Capabilities(signed_range=False, default_range=(0, 16)), plugin="tests")


_register_block_matchers()


def test_shift_columns_moves_content_and_zero_fills():
    x = torch.arange(6.0).view(1, 1, 1, 6)
    assert shift_columns(x, 2).flatten().tolist() == [2, 3, 4, 5, 0, 0]
    assert shift_columns(x, -2).flatten().tolist() == [0, 0, 0, 1, 2, 3]


@pytest.mark.parametrize("d", [-7, -3, 0, 4])
def test_shift_strategy_matches_native_on_real_crop(d):
    image = us3d_left()
    left, right = (t[None] for t in shifted_pair(image, 300, 400, 48, d))
    native = adapt(rsadapt.create_model("testbm_signed", disp_range=(-8, 8)), normalization="image")
    shifted = adapt(rsadapt.create_model("testbm_positive", disp_range=(0, 16)), disp_range=(-8, 8),
                    normalization="image")
    assert native.card.range_strategy == "native" and shifted.card.range_strategy == "shift"
    assert shifted.network.disp_range == (0, 16) and shifted.disp_range == (-8, 8)
    inner = (slice(None), slice(None), slice(4, -4), slice(12, -12))
    with torch.no_grad():
        out_native, out_shift = native(left, right).disparity, shifted(left, right).disparity
    assert torch.equal(out_native[inner], out_shift[inner])
    assert (out_shift[inner] == d).float().mean() > 0.98


def test_positive_only_network_rebuilt_for_shifted_range_and_native_refused():
    net = rsadapt.create_model("testbm_positive", disp_range=(0, 8))
    net.gain.data.fill_(1.5)
    model = adapt(net, disp_range=(-10, 6), normalization="none")
    assert model.network.disp_range == (0, 16) and float(model.network.gain.detach()) == 1.5
    with pytest.raises(RsadaptError, match="positive disparities"):
        adapt(rsadapt.create_model("testbm_positive", disp_range=(0, 8)), disp_range=(-4, 4),
              normalization="none", range_strategy="native")


def test_predict_right_by_mirror_trick_on_varying_disparity():
    image = us3d_left()
    left = image[None, :, 200:248, 300:360]
    # two halves at different shifts: the right view's disparity is read at x + d_r in the left
    right = torch.cat([image[None, :, 200:248, 300 - 5:330 - 5], image[None, :, 200:248, 330 + 3:360 + 3]], dim=-1)
    model = adapt(rsadapt.create_model("testbm_signed", disp_range=(-8, 8)), normalization="image")
    with torch.no_grad():
        d_r = model.predict_right(left, right).disparity[0, 0]
    assert (d_r[4:-4, 8:22] == -5).float().mean() > 0.95
    assert (d_r[4:-4, 38:52] == 3).float().mean() > 0.95


def test_dataset_normalisation_uses_stats_numbers_and_records_them():
    stats = Stats(bands=3, mean=[100.0, 110.0, 120.0], std=[10.0, 20.0, 40.0], count=[5, 5, 5], bit_depth=11)
    model = adapt(rsadapt.create_model("testbm_signed", disp_range=(-4, 4)), stats=stats)
    x = torch.full((1, 3, 2, 2), 140.0)
    assert model.normalize(x)[0, :, 0, 0].tolist() == pytest.approx([4.0, 1.5, 0.5])
    assert model.card.normalization.mean == stats.mean and model.card.normalization.std == stats.std
    assert model.card.bit_depth == 11
    imagenet = adapt(rsadapt.create_model("testbm_signed", disp_range=(-4, 4)), normalization="imagenet", bit_depth=8)
    assert imagenet.normalize(torch.full((1, 3, 1, 1), 255.0)).flatten().tolist() == pytest.approx(
        [(1 - 0.485) / 0.229, (1 - 0.456) / 0.224, (1 - 0.406) / 0.225], rel=1e-5)
    with pytest.raises(RsadaptError, match="needs stats"):
        adapt(rsadapt.create_model("testbm_signed", disp_range=(-4, 4)))


def test_image_normalisation_ignores_black_border():
    image = us3d_left()[None, :, :40, :40].clone()
    image[..., :, :8] = 0  # black border
    model = adapt(rsadapt.create_model("testbm_signed", disp_range=(-4, 4)), normalization="image")
    z = model.normalize(image)[..., :, 8:]
    assert z.mean(dim=(2, 3)).abs().max() < 1e-4
    assert (z.std(dim=(2, 3), unbiased=False) - 1).abs().max() < 1e-3
    assert model.normalize(image)[..., :, :8].abs().max() == 0


def test_native_range_change_rebuilds_with_same_weights():
    net = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16))
    model = adapt(net, disp_range=(-32, 32), normalization="image")
    assert model.network.disp_range == (-32, 32) and model.card.range_strategy == "native"
    for key, value in net.state_dict().items():
        assert torch.equal(value, model.network.state_dict()[key]), key


def _learn_negative_shift(arch: str, build_range, steps: int, lr: float, **kwargs) -> float:
    image = us3d_left()
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    shifts, size = (-6, -2), 64

    def batch(points):
        pairs = [shifted_pair(image, y, x, size, shifts[i % 2]) for i, (y, x) in enumerate(points)]
        disp = torch.stack([torch.full((1, size, size), float(shifts[i % 2])) for i in range(len(points))])
        return {"left": torch.stack([p[0] for p in pairs]), "right": torch.stack([p[1] for p in pairs]), "disp": disp}

    model = adapt(rsadapt.create_model(arch, disp_range=build_range, **kwargs), disp_range=(-8, 8),
                  normalization="image")
    loss = build_loss("supervised")
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    for _ in range(steps):
        ys = torch.randint(0, 512, (4,), generator=gen).tolist()
        xs = torch.randint(16, 512, (4,), generator=gen).tolist()
        opt.zero_grad()
        loss(model, batch(list(zip(ys, xs)))).total.backward()
        opt.step()
    model.eval()
    held_out = batch([(700, 700), (700, 700), (800, 600), (800, 600)])  # never seen (y ≥ 512)
    with torch.no_grad():
        pred = model(held_out["left"], held_out["right"]).disparity
    assert pred.min() < 0  # the signed range is really produced
    return float((pred - held_out["disp"]).abs().mean())


def test_shift_strategy_learns_negative_shift_on_gwc_timm():
    assert _learn_negative_shift("gwc_timm_tiny", (0, 16), steps=100, lr=2e-3) < 1.0


def test_native_path_learns_negative_shift_on_hmsmnet():
    # 300 steps at 2e-3: ~0.1 px with 1 or 2 threads (150 steps at 5e-3 was 0.95–1.98 px, thread dependent).
    # Two residual blocks: the tiny variant's ten (the faithful structure) learn this slower than the test
    # can afford; the native signed path under test is the same.
    assert _learn_negative_shift("hmsmnet_tiny", (-8, 8), steps=300, lr=2e-3, dilations=(1, 2)) < 1.0


def test_compute_stats_equals_numpy_over_valid_pixels(tmp_path):
    image = us3d_left()
    samples = []
    for i, (y, x) in enumerate([(0, 0), (300, 500), (600, 200)]):
        left, right = image[:, y:y + 40, x:x + 50].clone(), image[:, y + 5:y + 45, x:x + 50].clone()
        left[:, :, :6] = 0  # black border: all bands zero
        right[:, :3, :] = 7  # image nodata value
        samples.append({"left": left, "right": right, "meta": {"id": str(i), "bit_depth": 8}})
    stats = compute_stats(samples, nodata=7, progress=False)
    pixels = []
    for s in samples:
        for view in ("left", "right"):
            a = s[view].numpy().astype(np.float64).reshape(3, -1)
            keep = (a != 0).any(axis=0) & ~(a == 7).any(axis=0)
            pixels.append(a[:, keep])
    ref = np.concatenate(pixels, axis=1)
    assert stats.count == [ref.shape[1]] * 3 and stats.bit_depth == 8 and stats.n_images == 6
    np.testing.assert_allclose(stats.mean, ref.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(stats.std, ref.std(axis=1), rtol=1e-10)
    stats.save(tmp_path / "stats.json")
    assert Stats.load(tmp_path / "stats.json") == stats
    (tmp_path / "bad.json").write_text(json.dumps({**stats.to_dict(), "colour": 1}))
    with pytest.raises(RsadaptError, match="unknown key 'colour'"):
        Stats.load(tmp_path / "bad.json")


def test_stats_cli_on_shared_us3d(tmp_path, capsys):
    if not US3D.is_dir():
        pytest.skip(f"shared US3D data not found at {US3D}")
    from rsadapt.cli.main import main

    out = tmp_path / "stats.json"
    assert main(["stats", f"us3d:{US3D}", "--max-samples", "1", "--out", str(out), "--quiet"]) == 0
    stats = Stats.load(out)
    ds = rsadapt.load_dataset(f"us3d:{US3D}")
    sample = ds[0]
    assert stats.bands == 3 and stats.bit_depth == 8 and stats.n_images == 2
    both = torch.cat([sample["left"].reshape(3, -1), sample["right"].reshape(3, -1)], dim=1).double()
    keep = (both != 0).any(dim=0)
    np.testing.assert_allclose(stats.mean, both[:, keep].mean(dim=1).numpy(), rtol=1e-9)
    assert "3 bands, 8-bit" in capsys.readouterr().out


def test_adapt_refuses_double_wrap_and_card_round_trips():
    model = adapt(rsadapt.create_model("testbm_signed", disp_range=(-4, 4)), normalization="image", tag="t1")
    assert isinstance(model, SatelliteModel) and model.card.name == "testbm_signed.t1"
    assert rsadapt.ModelCard.from_json(model.card.to_json()) == model.card
    with pytest.raises(RsadaptError, match="already adapted"):
        adapt(model)
