"""Sample → sample transforms. Spatial ones move every per-pixel tensor together; NaN disparities and
the ``valid`` mask travel with the pixels. Random ones draw from their own ``torch.Generator`` (pass a
generator or an int seed) so a training run is reproducible."""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from ..errors import RsadaptError

PIXEL_KEYS = ("left", "right", "disp", "disp_right", "valid", "occlusion", "occlusion_right")


def _generator(generator: torch.Generator | int | None) -> torch.Generator:
    if isinstance(generator, torch.Generator):
        return generator
    g = torch.Generator()
    g.manual_seed(int(generator) if generator is not None else torch.seed())
    return g


def _image_mask(image: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(image).all(0, keepdim=True) & (image != 0).any(0, keepdim=True)


def _crop(sample: dict, top: int, left: int, h: int, w: int) -> dict:
    out = dict(sample)
    for key in PIXEL_KEYS:
        if key in sample:
            out[key] = sample[key][..., top:top + h, left:left + w]
    return out


class RandomCrop:
    """A random ``h``×``w`` window (default 512², the study's); images smaller than that are kept whole
    along that axis."""

    def __init__(self, h: int = 512, w: int | None = None, generator: torch.Generator | int | None = None) -> None:
        self.h, self.w = int(h), int(w if w is not None else h)
        if self.h < 1 or self.w < 1:
            raise RsadaptError(f"RandomCrop size must be positive, got {h}x{w}")
        self.generator = _generator(generator)

    def __call__(self, sample: dict) -> dict:
        H, W = sample["left"].shape[-2:]
        h, w = min(self.h, H), min(self.w, W)
        top = int(torch.randint(0, H - h + 1, (1,), generator=self.generator))
        left = int(torch.randint(0, W - w + 1, (1,), generator=self.generator))
        return _crop(sample, top, left, h, w)


class CenterCrop:
    def __init__(self, h: int, w: int | None = None) -> None:
        self.h, self.w = int(h), int(w if w is not None else h)

    def __call__(self, sample: dict) -> dict:
        H, W = sample["left"].shape[-2:]
        h, w = min(self.h, H), min(self.w, W)
        return _crop(sample, (H - h) // 2, (W - w) // 2, h, w)


class HorizontalFlipSwap:
    """Mirror both views and swap them: new left = flip(right), new right = flip(left), new disp =
    flip(disp_right), new disp_right = flip(disp). With x_right = x_left − d the values keep their sign.
    A sample with ``disp`` but no ``disp_right`` cannot be flipped exactly and is returned unchanged."""

    def __init__(self, p: float = 0.5, generator: torch.Generator | int | None = None) -> None:
        self.p = float(p)
        self.generator = _generator(generator)

    def __call__(self, sample: dict) -> dict:
        if float(torch.rand((), generator=self.generator)) >= self.p:
            return sample
        if "disp" in sample and "disp_right" not in sample:
            return sample
        out = dict(sample)
        flip = lambda t: torch.flip(t, dims=(-1,))  # noqa: E731
        out["left"], out["right"] = flip(sample["right"]), flip(sample["left"])
        for a, b in (("disp", "disp_right"), ("occlusion", "occlusion_right")):
            out.pop(a, None), out.pop(b, None)
            if b in sample:
                out[a] = flip(sample[b])
            if a in sample:
                out[b] = flip(sample[a])
        out["valid"] = torch.isfinite(out["disp"]) if "disp" in out else _image_mask(out["left"])
        return out


class PhotometricJitter:
    """Brightness, contrast and gamma changes, drawn independently per view (as between two acquisition
    dates). Values are scaled by the sample's bit depth (``meta['bit_depth']``) so 8-, 11- and 16-bit
    data get the same relative change; fill pixels (all bands 0) stay 0."""

    def __init__(self, brightness: float = 0.1, contrast: float = 0.1, gamma: float = 0.1,
                 per_view: bool = True, generator: torch.Generator | int | None = None) -> None:
        self.brightness, self.contrast, self.gamma = float(brightness), float(contrast), float(gamma)
        self.per_view = per_view
        self.generator = _generator(generator)

    def _params(self) -> tuple[float, float, float]:
        u = (torch.rand(3, generator=self.generator) * 2 - 1).tolist()
        return 1 + self.contrast * u[0], self.brightness * u[1], 2.0 ** (self.gamma * u[2])

    def _apply(self, image: torch.Tensor, peak: float, params) -> torch.Tensor:
        contrast, brightness, gamma = params
        mask = _image_mask(image)
        x = (image / peak).clamp(0, 1) ** gamma
        mean = x[mask.expand_as(x)].mean() if bool(mask.any()) else x.mean()
        x = ((x - mean) * contrast + mean + brightness).clamp(0, 1) * peak
        return torch.where(mask, x, image)

    def __call__(self, sample: dict) -> dict:
        bit_depth = int(sample.get("meta", {}).get("bit_depth", 8))
        peak = float(2 ** bit_depth - 1) if bit_depth <= 16 else float(sample["left"].max().clamp(min=1))
        out = dict(sample)
        p_left = self._params()
        p_right = self._params() if self.per_view else p_left
        out["left"] = self._apply(sample["left"], peak, p_left)
        out["right"] = self._apply(sample["right"], peak, p_right)
        return out


class SelectBands:
    def __init__(self, bands: Sequence[int]) -> None:
        self.bands = [int(b) for b in bands]
        if not self.bands or min(self.bands) < 0:
            raise RsadaptError(f"SelectBands needs non-negative band indices, got {bands!r}")

    def __call__(self, sample: dict) -> dict:
        n = sample["left"].shape[0]
        if max(self.bands) >= n:
            raise RsadaptError(f"sample {sample.get('meta', {}).get('id', '?')}: has {n} band(s); "
                               f"cannot select bands {self.bands}")
        out = dict(sample)
        out["left"], out["right"] = sample["left"][self.bands], sample["right"][self.bands]
        if "meta" in out:
            out["meta"] = dict(out["meta"], bands=len(self.bands))
        return out


class Compose:
    def __init__(self, transforms: Sequence[Callable]) -> None:
        self.transforms = list(transforms)

    def __call__(self, sample: dict) -> dict:
        for t in self.transforms:
            sample = t(sample)
        return sample
