"""Checkpoint conversion: the authors' ``.ckpt``/``.tar``/``.pth`` (or an rsadapt safetensors file) →
an adapted rsadapt model directory (``model.safetensors`` + ``card.json``).

Pickles are read with ``torch.load(weights_only=True)`` only: a file that needs arbitrary code to
unpickle is refused. Training scripts wrap the weights as ``{"model": sd}`` or ``{"state_dict": sd}``
and DataParallel prefixes every key with ``module.``; both are undone. A 3-band first convolution is
fitted to ``in_chans`` bands by the plugin's own load hook when it has one, else generically as timm's
``adapt_input_conv`` does (sum for 1 band; repeat and rescale otherwise) on the network's declared
first conv (``network.first_conv``, else its first ≥ 3-dim weight) only; any other shape mismatch is
an error naming the key.
"""
from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Any

import torch

from .card import Training
from .errors import RsadaptError
from .zoo import check_state_dict, save_pretrained

WRAPPER_KEYS = ("model", "state_dict", "model_state_dict", "net")


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The state_dict inside a checkpoint file, unwrapped and without ``module.`` prefixes."""
    path = Path(path)
    if not path.is_file():
        raise RsadaptError(f"{path}: checkpoint not found")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except Exception as exc:  # noqa: BLE001
            raise RsadaptError(f"{path}: not a readable safetensors file: {exc}") from None
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RsadaptError(f"{path}: refused: the checkpoint needs arbitrary code to unpickle and only "
                           f"weights_only=True loading is allowed ({first[:160]})") from None
    except Exception as exc:  # noqa: BLE001 - truncated / not a torch file
        raise RsadaptError(f"{path}: cannot read checkpoint: {type(exc).__name__}: {str(exc).splitlines()[0][:160]}") from None
    return unwrap_state_dict(obj, str(path))


def unwrap_state_dict(obj: Any, where: str) -> dict[str, torch.Tensor]:
    if isinstance(obj, dict):
        for key in WRAPPER_KEYS:
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not obj:
        raise RsadaptError(f"{where}: no state_dict found (expected a dict of tensors, or one under "
                           f"{', '.join(repr(k) for k in WRAPPER_KEYS)})")
    tensors = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise RsadaptError(f"{where}: the checkpoint holds no tensors")
    if all(k.startswith("module.") for k in tensors):
        tensors = {k[len("module."):]: v for k, v in tensors.items()}
    return tensors


def first_conv_keys(network: torch.nn.Module) -> tuple[str, ...]:
    """The input convolution weight(s) a band-count refit may touch: those the network declares in a
    ``first_conv`` attribute (a key or a tuple of keys, as timm's pretrained configs name it), else the
    first weight of ≥ 3 dims in the network's own order — never an inner layer."""
    declared = getattr(network, "first_conv", None)
    if isinstance(declared, str):
        return (declared,)
    if isinstance(declared, (tuple, list)) and declared and all(isinstance(k, str) for k in declared):
        return tuple(declared)
    first = next((k for k, v in network.state_dict().items() if v.dim() >= 3), None)
    return (first,) if first is not None else ()


def _refit_bands(tensor: torch.Tensor, dst: int) -> torch.Tensor:
    src = tensor.shape[1]
    weight = tensor.float()
    if dst == 1:
        weight = weight.sum(dim=1, keepdim=True)
    else:  # repeat the source bands and rescale so the response to a flat image is unchanged
        weight = weight.repeat(1, math.ceil(dst / src), *([1] * (tensor.dim() - 2)))[:, :dst] * (src / dst)
    return weight.to(tensor.dtype)


def fit_first_conv(state: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], keys=None,
                   where: str = "checkpoint") -> str | None:
    """Refit, in place, the declared input conv (``keys``; default: the first ≥ 3-dim weight of
    ``expected``) when it differs from the model only in its input-channel count — a network trained on
    another band count. A first conv that differs otherwise is an error naming it; other layers are never
    refitted (their mismatches are reported by the strict check that follows)."""
    if keys is None:
        keys = tuple(k for k, v in expected.items() if v.dim() >= 3)[:1]
    fitted = None
    for key in keys:
        tensor, want = state.get(key), expected.get(key)
        if tensor is None or want is None or tensor.shape == want.shape:
            continue
        if tensor.dim() != want.dim() or tensor.dim() < 3 or tensor.shape[0] != want.shape[0] \
                or tensor.shape[2:] != want.shape[2:]:
            raise RsadaptError(f"{where}: first conv {key} has shape {tuple(tensor.shape)}, the model's is "
                               f"{tuple(want.shape)}: only its input-band count (dim 1) can be refitted")
        state[key] = _refit_bands(tensor, want.shape[1])
        fitted = fitted or key
    return fitted


def load_converted(network: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> str | None:
    """Strict load; the plugin's own load hooks (band adaptation) get the first chance, then the refit
    of the declared first conv only. Returns the refit key, if any."""
    try:
        network.load_state_dict(dict(state), strict=True)
        return None
    except RuntimeError:
        pass
    state = dict(state)
    fitted = fit_first_conv(state, network.state_dict(), first_conv_keys(network), where)
    check_state_dict(network, state, where)
    network.load_state_dict(state, strict=True)
    return fitted


def convert_checkpoint(arch: str, src: str | Path, out: str | Path, *, disp_range, stats=None,
                       normalization: str | None = None, in_chans: int = 3, tag: str | None = None,
                       bit_depth: int | None = None, **arch_kwargs: Any) -> Path:
    """Build ``arch`` adapted to ``disp_range``, load ``src`` strictly into it, write ``out``."""
    from .adapter import Stats, adapt

    stats = Stats.coerce(stats)
    if normalization is None:
        normalization = "dataset" if stats is not None else None
    if normalization is None:
        raise RsadaptError("convert: give --stats stats.json (dataset normalisation) or --normalization MODE")
    state = read_checkpoint(src)  # before building: a bad file fails fast
    model = adapt(arch, disp_range=disp_range, stats=stats, normalization=normalization, in_chans=in_chans,
                  bit_depth=bit_depth, **arch_kwargs)
    fitted = load_converted(model.network, state, str(src))
    note = f"converted from {Path(src).name}" + (f" (input conv {fitted} refit to {in_chans} bands)" if fitted else "")
    return save_pretrained(model, out, tag=tag or "", training=Training(manner="converted"), source=note)
