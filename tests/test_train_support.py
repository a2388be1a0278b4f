"""Stand-ins for the trainer tests, registered as a real plugin (model ``standin_tiny`` and dataset kind
``standin``) so the trainer is exercised through its config path: registry, adapter, real losses.

- ``standin_tiny``: learned 3×3 features, a cost volume over the half-open range and a soft-argmin —
  tiny, BatchNorm-free (so a data-parallel run equals a single-process one exactly, see the DDP test).
- ``standin:N?size=S&seed=K``: N synthetic 8-bit RGB pairs with a piecewise-constant signed
  disparity (a box in front of a plane); the left view is the right one resampled at x − d, exactly.

Run as a script it registers the plugin and runs the ``rsadapt`` CLI (for subprocess / torchrun tests).
"""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import rsadapt
from rsadapt import Capabilities, ScalePrediction, StereoOutput, hookimpl
from rsadapt.errors import RsadaptError

RANGE = (-8, 8)


class StandinNet(nn.Module):
    def __init__(self, disp_range=RANGE, in_chans: int = 3, width: int = 6) -> None:
        super().__init__()
        self.disp_range = tuple(int(v) for v in disp_range)
        self.in_chans = in_chans
        self.features = nn.Sequential(nn.Conv2d(in_chans, width, 3, padding=1), nn.ReLU(),
                                      nn.Conv2d(width, width, 3, padding=1))
        self.log_sharpness = nn.Parameter(torch.tensor(0.0))

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        dmin, dmax = self.disp_range
        fl, fr = self.features(left), self.features(right)
        pad = max(abs(dmin), abs(dmax))
        frp = F.pad(fr, (pad, pad))
        width = left.shape[-1]
        # right feature at column x - d for every candidate d of [dmin, dmax)
        costs = [-(fl - frp[..., pad - d: pad - d + width]).abs().mean(1) for d in range(dmin, dmax)]
        prob = torch.softmax(torch.stack(costs, 1) * 4.0 * self.log_sharpness.exp(), dim=1)
        values = torch.arange(dmin, dmax, dtype=prob.dtype, device=prob.device).view(1, -1, 1, 1)
        disp = (prob * values).sum(1, keepdim=True)
        return StereoOutput(disp, [ScalePrediction(disp, 1, "final")] if self.training else [])


def standin_tiny(disp_range=RANGE, in_chans: int = 3, **kwargs) -> StandinNet:
    return StandinNet(disp_range, in_chans, **kwargs)


def _smooth_noise(rng: np.random.Generator, h: int, w: int, bands: int) -> np.ndarray:
    x = rng.random((bands, h, w))
    k = np.array([1, 4, 6, 4, 1], dtype=np.float64) / 16.0
    for axis in (1, 2):
        x = np.apply_along_axis(lambda v: np.convolve(np.pad(v, 2, mode="wrap"), k, mode="valid"), axis, x)
    return 10 + 235 * (x - x.min()) / max(np.ptp(x), 1e-9)


def make_pair(seed: int, size: int) -> dict:
    rng = np.random.default_rng(seed)
    disp = np.full((size, size), rng.uniform(-5, 5))
    t, l = rng.integers(0, size // 2, 2)
    disp[t: t + size // 2, l: l + size // 2] = rng.uniform(-5, 5)
    right = _smooth_noise(rng, size, size, 3)
    cols = np.arange(size, dtype=np.float64)
    left = np.stack([np.stack([np.interp(cols - disp[y], cols, right[b, y]) for y in range(size)])
                     for b in range(3)])
    return {"left": torch.tensor(left, dtype=torch.float32), "right": torch.tensor(right, dtype=torch.float32),
            "disp": torch.tensor(disp, dtype=torch.float32)[None], "valid": torch.ones(1, size, size, dtype=torch.bool),
            "meta": {"id": f"standin-{seed}", "dataset": "standin", "city": "standin", "sensor": "rgb", "files": "",
                     "bit_depth": 8, "bands": 3, "nodata": float("nan")}}


class StandinDataset(torch.utils.data.Dataset):
    def __init__(self, n: int, size: int, seed: int) -> None:
        self.n, self.size, self.seed = n, size, seed
        self.spec = f"standin:{n}?size={size}&seed={seed}"
        self.gt = True
        self.bands = 3
        self._cache: dict[int, dict] = {}

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.n:
            raise IndexError(index)
        if index not in self._cache:
            self._cache[index] = make_pair(self.seed * 10_000 + index, self.size)
        return dict(self._cache[index])


def open_standin(location: str, options) -> StandinDataset:
    try:
        n = int(location)
    except ValueError:
        raise RsadaptError(f"standin:{location}: the location must be a sample count") from None
    return StandinDataset(n, options.pop_int("size", minimum=8) or 32, options.pop_int("seed", minimum=0) or 0)


@hookimpl
def rsadapt_register_models(registry):
    registry.register("standin_tiny", standin_tiny, capabilities=Capabilities(default_range=RANGE),
                      description="trainer test stand-in")


@hookimpl
def rsadapt_register_datasets(registry):
    registry.register("standin", open_standin, description="trainer test stand-in")


PLUGIN_NAME = "standin"


def register() -> None:
    from rsadapt.plugins import get_host

    if "standin_tiny" not in get_host().models:
        rsadapt.register_plugin(sys.modules[__name__], PLUGIN_NAME)


def unregister() -> None:
    """Leave the process-wide registry as found (other test modules iterate it)."""
    from rsadapt.plugins import get_host

    host = get_host()
    host.models.remove_plugin(PLUGIN_NAME)
    host.datasets.remove_plugin(PLUGIN_NAME)
    plugin = host.pm.get_plugin(PLUGIN_NAME)
    if plugin is not None:
        host.pm.unregister(plugin)
    host.plugins[:] = [p for p in host.plugins if p.name != PLUGIN_NAME]


@pytest.fixture(scope="module", autouse=False)
def standin_plugin():
    """Module fixture: the stand-in plugin registered for the module's tests, removed afterwards."""
    register()
    yield
    unregister()


def base_config(**overrides) -> dict:
    """A small unsupervised config on the stand-ins (seconds on one CPU core)."""
    cfg = {"model": {"arch": "standin_tiny"}, "adapter": {"normalization": "image"},
           "data": {"train": "standin:8?size=32&seed=1", "val": "standin:2?size=32&seed=2", "crop": [24, 24],
                    "batch_size": 2},
           "manner": "unsupervised", "loss": {"occlusion_tau": [1.0], "census_patch": 3},
           "optim": {"preset": "custom", "lr": 1e-2}, "epochs": 2, "seed": 3, "device": "cpu",
           "log": {"quiet": True, "curves": False}}
    for key, value in overrides.items():
        section, _, leaf = key.partition("__")
        if leaf:
            cfg.setdefault(section, {})[leaf] = value
        else:
            cfg[section] = value
    return cfg


if __name__ == "__main__":
    register()
    from rsadapt.cli.main import main

    sys.exit(main(sys.argv[1:]))
