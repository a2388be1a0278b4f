"""A fixed encoder whose pooled features describe a domain: a pretrained timm backbone when timm and its
weights are available here, otherwise the Siamese feature extractor of a zoo model (a network trained on
satellite pairs already holds the features that matter to matching).

Each crop becomes the per-channel mean and standard deviation of every feature map the encoder returns.
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import RsadaptError

DEFAULT_ZOO_ENCODER = "hmsmnet_lite.synth"
TIMM_BACKBONE = "resnet18"
# attribute names of the shared 2D feature extractor in the plugin networks (hmsmnet, cfnet, gwc_timm)
FEATURE_ATTRS = ("features", "feature_extraction", "backbone")


class FixedEncoder:
    """``encode(left_hwc, bit_depth) -> 1-D feature vector``; ``name`` says which encoder it is."""

    def __init__(self, module: torch.nn.Module, in_chans: int, name: str, imagenet: bool = False) -> None:
        self.module = module.eval()
        self.in_chans = int(in_chans)
        self.name = name
        self.imagenet = imagenet

    def _input(self, image_hwc: np.ndarray, bit_depth: int) -> torch.Tensor:
        arr = np.nan_to_num(np.asarray(image_hwc, np.float32))
        arr = arr[..., None] if arr.ndim == 2 else arr
        if arr.shape[2] != self.in_chans:  # another band count: the gray level in every channel
            arr = np.repeat(arr.mean(axis=2, keepdims=True), self.in_chans, axis=2)
        x = torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))[None]
        if self.imagenet:
            x = x / float(2 ** int(bit_depth) - 1)
            mean = torch.tensor([0.485, 0.456, 0.406][: self.in_chans]).view(1, -1, 1, 1)
            std = torch.tensor([0.229, 0.224, 0.225][: self.in_chans]).view(1, -1, 1, 1)
            return (x - mean) / std
        from .descriptors import data_pixels

        data = data_pixels(image_hwc)
        if data is not None and data.any():  # nodata pixels enter no statistic and stay at 0
            values = x[..., torch.from_numpy(data)]
            mean = values.mean(dim=-1)[..., None, None]
            std = values.std(dim=-1)[..., None, None].nan_to_num(0.0).clamp_min(1e-6)
            return ((x - mean) / std) * torch.from_numpy(data).to(x.dtype)
        mean = x.mean(dim=(2, 3), keepdim=True)
        std = x.std(dim=(2, 3), keepdim=True).clamp_min(1e-6)
        return (x - mean) / std  # the zoo models' "image" normalisation

    @torch.inference_mode()
    def encode(self, image_hwc: np.ndarray, bit_depth: int) -> np.ndarray:
        out = self.module(self._input(image_hwc, bit_depth))
        maps = _feature_maps(out)
        if not maps:
            raise RsadaptError(f"encoder {self.name}: returned no B×C×H×W feature map")
        parts = []
        for m in maps:
            m = m.float()
            parts += [m.mean(dim=(2, 3))[0], m.std(dim=(2, 3))[0]]
        return torch.cat(parts).numpy().astype(np.float64)


def _feature_maps(out) -> list[torch.Tensor]:
    if isinstance(out, torch.Tensor):
        return [out] if out.dim() == 4 else []
    if isinstance(out, dict):
        out = list(out.values())
    if isinstance(out, (list, tuple)):
        return [m for item in out for m in _feature_maps(item)]
    return []


def _timm_encoder() -> FixedEncoder | None:
    try:
        import timm
    except ImportError:
        return None
    try:
        module = timm.create_model(TIMM_BACKBONE, pretrained=True, features_only=True, out_indices=(1, 2))
    except Exception:  # noqa: BLE001 - no weights here (offline, no cache): a random backbone is no reference
        return None
    return FixedEncoder(module, 3, f"timm:{TIMM_BACKBONE}", imagenet=True)


def zoo_encoder(tag: str = DEFAULT_ZOO_ENCODER) -> FixedEncoder:
    from .. import zoo

    model = zoo.load_model(tag, pretrained=True)
    network = model.network
    for attr in FEATURE_ATTRS:
        module = getattr(network, attr, None)
        if isinstance(module, torch.nn.Module):
            return FixedEncoder(module, model.in_chans, f"zoo:{tag}.{attr}")
    raise RsadaptError(f"--encoder {tag}: its network {type(network).__name__} has no feature extractor "
                       f"attribute ({', '.join(FEATURE_ATTRS)}); choose another zoo model or --encoder none")


def build_encoder(spec: str | None = "auto") -> FixedEncoder | None:
    """``auto``: timm's pretrained backbone if available, else :data:`DEFAULT_ZOO_ENCODER` (else none when
    the zoo lacks it); ``timm``; ``none``; or a zoo tag."""
    spec = "auto" if spec is None else str(spec)
    if spec == "none":
        return None
    if spec in ("auto", "timm"):
        enc = _timm_encoder()
        if enc is not None:
            return enc
        if spec == "timm":
            raise RsadaptError("--encoder timm: timm or its pretrained resnet18 weights are not available here "
                               "(pip install timm, with network access once; or use --encoder auto)")
        from .. import zoo

        if DEFAULT_ZOO_ENCODER not in zoo.list_tags():
            return None
        return zoo_encoder(DEFAULT_ZOO_ENCODER)
    return zoo_encoder(spec)
