"""Weights in and out of a network: checkpoint unwrapping, band-count refits of the input convs, the
strict key/shape check. One implementation for ``load_state_dict``, ``rsadapt convert`` and the zoo.

A network declares its input conv(s) in ``Capabilities.first_conv`` (timm's ``first_conv``); weights
trained on another band count are refitted there only — sum over the bands for one band (a gray image
equal to every band of an RGB one then gives the same response), otherwise the bands repeated and
rescaled by src/dst (timm's ``adapt_input_conv``), which keeps the response to equal bands. Any other
layer that does not fit is an error naming it.
"""
from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Any, Iterable

import torch
from torch import nn

from ..errors import RsadaptError
from ..registry import InputConv, _input_convs

WRAPPER_KEYS = ("model", "state_dict", "model_state_dict", "net")


def adapt_input_conv(weight: torch.Tensor, in_chans: int, *, lead: int = 0, groups: int = 1) -> torch.Tensor:
    """An input-conv weight O×(lead + groups·C)×k… refitted to O×(lead + groups·in_chans)×k….

    The ``lead`` channels are kept; each of the ``groups`` blocks of C band channels becomes in_chans
    channels: summed for one band, else repeated cyclically and rescaled by C / in_chans."""
    src = (weight.shape[1] - lead) // groups
    if src == in_chans:
        return weight
    parts = [weight[:, :lead]] if lead else []
    for g in range(groups):
        block = weight[:, lead + g * src: lead + (g + 1) * src].float()
        if in_chans == 1:
            block = block.sum(dim=1, keepdim=True)
        else:
            reps = [1, math.ceil(in_chans / src)] + [1] * (weight.dim() - 2)
            block = block.repeat(*reps)[:, :in_chans] * (src / in_chans)
        parts.append(block.to(weight.dtype))
    return torch.cat(parts, dim=1)


def declared_input_convs(network: nn.Module) -> tuple[InputConv, ...]:
    """The network's own ``first_conv`` attribute (per instance) when it has one, else its
    ``Capabilities.first_conv`` (set on every network the registry builds)."""
    own = getattr(network, "first_conv", None)
    if own:
        return _input_convs(own)
    caps = getattr(network, "capabilities", None)
    return tuple(getattr(caps, "first_conv", ()) or ())


def input_convs(network: nn.Module) -> tuple[InputConv, ...]:
    """The convs a band-count refit may touch: the declared input convs, else the first weight of
    ≥ 3 dims in the network's own order — never an inner layer."""
    declared = declared_input_convs(network)
    if declared:
        return declared
    first = next((k for k, v in network.state_dict().items() if v.dim() >= 3), None)
    return (InputConv(first),) if first is not None else ()


def input_conv_keys(network: nn.Module) -> tuple[str, ...]:
    return tuple(c.key for c in input_convs(network))


def _band_count(conv: InputConv, channels: int) -> int | None:
    src = (channels - conv.lead) / conv.groups
    return int(src) if src >= 1 and src.is_integer() else None


def refit_input_convs(state: dict[str, torch.Tensor], expected: dict[str, Any], convs: Iterable,
                      where: str = "checkpoint", *, strict: bool = True, prefix: str = "") -> str | None:
    """Refit, in place, each input conv of ``state`` that differs from ``expected`` (a state_dict or
    key → shape) only in its band channels. With ``strict`` an input conv that differs otherwise is an
    error naming it; without, it is left for the strict load to report. Returns the first refit key."""
    fitted = None
    for conv in _input_convs(tuple(convs)):
        key = prefix + conv.key
        tensor, want = state.get(key), expected.get(conv.key)
        if tensor is None or want is None:
            continue
        want_shape = tuple(want.shape) if hasattr(want, "shape") else tuple(want)
        if tuple(tensor.shape) == want_shape:
            continue
        src, dst = _band_count(conv, tensor.shape[1]), _band_count(conv, want_shape[1])
        fits = (tensor.dim() == len(want_shape) >= 3 and tensor.shape[0] == want_shape[0]
                and tuple(tensor.shape[2:]) == want_shape[2:] and src is not None and dst is not None)
        if not fits:
            if strict:
                raise RsadaptError(f"{where}: first conv {conv.key} has shape {tuple(tensor.shape)}, the model's is "
                                   f"{want_shape}: only its input-band count (dim 1) can be refitted")
            continue
        state[key] = adapt_input_conv(tensor, dst, lead=conv.lead, groups=conv.groups)
        fitted = fitted or conv.key
    return fitted


def _refit_on_load(module: nn.Module, state_dict, prefix, local_metadata, strict, missing, unexpected, errors) -> None:
    convs = declared_input_convs(module)
    if not convs:
        return
    shapes = {}
    for conv in convs:
        try:
            shapes[conv.key] = tuple(module.get_parameter(conv.key).shape)
        except AttributeError:
            continue
    refit_input_convs(state_dict, shapes, convs, strict=False, prefix=prefix)


def refit_bands_on_load(network: nn.Module) -> nn.Module:
    """Make ``network.load_state_dict`` accept weights saved for another band count (its declared input
    convs are refitted first). Idempotent; the registry's builder does it for every network."""
    if not getattr(network, "_rsadapt_band_refit", False):
        network.register_load_state_dict_pre_hook(_refit_on_load)
        network._rsadapt_band_refit = True
    return network


def _holds_tensors(obj: Any) -> bool:
    return isinstance(obj, dict) and any(isinstance(v, torch.Tensor) for v in obj.values())


def _tensor_dicts(obj: Any, path: tuple = (), depth: int = 4) -> list[tuple]:
    """``(key path, dict)`` of every dict holding tensors inside ``obj`` (dicts only, ``depth`` levels)."""
    if not isinstance(obj, dict) or depth == 0:
        return []
    if _holds_tensors(obj):
        return [(path, obj)]
    return [found for k, v in obj.items() for found in _tensor_dicts(v, path + (k,), depth - 1)]


def unwrap_state_dict(obj: Any, where: str) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint object: ``{"model": sd}``-style wrappers (training scripts), nested
    ones (``{"model": {"state_dict": sd}}``, ``{"checkpoint": {"net": sd}}``: the wrapper keys first, else
    the one dict of tensors inside) and the DataParallel ``module.`` prefix undone."""
    while isinstance(obj, dict) and not _holds_tensors(obj):
        inner = next((obj[k] for k in WRAPPER_KEYS if isinstance(obj.get(k), dict) and _tensor_dicts(obj[k])), None)
        if inner is None:
            break
        obj = inner
    if isinstance(obj, dict) and not _holds_tensors(obj):
        found = _tensor_dicts(obj)
        if len(found) == 1:
            obj = found[0][1]
        elif found:
            places = ", ".join("/".join(map(repr, p)) for p, _ in found[:4])
            raise RsadaptError(f"{where}: the checkpoint holds several state_dicts ({places}); save the one to load "
                               f"alone (torch.save(ckpt[...], 'weights.pth'))")
    if not isinstance(obj, dict) or not obj:
        raise RsadaptError(f"{where}: no state_dict found (expected a dict of tensors, or one under "
                           f"{', '.join(repr(k) for k in WRAPPER_KEYS)})")
    tensors = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        keys = ", ".join(repr(str(k)) for k in list(obj)[:6]) + (", ..." if len(obj) > 6 else "")
        raise RsadaptError(f"{where}: the checkpoint holds no tensors (keys: {keys})")
    if all(k.startswith("module.") for k in tensors):
        tensors = {k[len("module."):]: v for k, v in tensors.items()}
    return tensors


def read_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - a corrupt file is a user error
        raise RsadaptError(f"{path}: not a readable safetensors file: {exc}") from None


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The state_dict inside a checkpoint file (safetensors, or a pickle read with
    ``torch.load(weights_only=True)`` only), unwrapped and without ``module.`` prefixes."""
    path = Path(path)
    if not path.is_file():
        raise RsadaptError(f"{path}: checkpoint not found")
    if path.suffix == ".safetensors":
        return read_safetensors(path)
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise RsadaptError(f"{path}: refused: the checkpoint needs arbitrary code to unpickle"
                           f"{_unpickle_culprit(str(exc))}, and only weights_only=True loading is allowed; if "
                           f"you trust the file, save its state_dict alone (torch.save(state_dict, "
                           f"'weights.pth')) and convert that") from None
    except Exception as exc:  # noqa: BLE001 - truncated / not a torch file
        raise RsadaptError(f"{path}: cannot read checkpoint: {type(exc).__name__}: {str(exc).splitlines()[0][:160]}") from None
    return unwrap_state_dict(obj, str(path))


def _unpickle_culprit(message: str) -> str:
    """`` (it stores NAME)`` from torch's weights-only refusal — the object it would have to run — or ""."""
    import re

    found = re.search(r"GLOBAL\s+([A-Za-z_][\w.]*)", message)
    return f" (it stores {found.group(1)})" if found else ""


def check_finite(state: dict[str, torch.Tensor], where: str) -> None:
    """Refuse weights holding NaN or ±inf (a diverged run or a damaged file), naming the first tensor:
    loaded, they would predict nodata everywhere without a word."""
    for key, value in state.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise RsadaptError(f"{where}: tensor {key} {tuple(value.shape)} holds {bad} non-finite value(s) "
                               f"(NaN or inf); refusing these weights")


def check_state_dict(module: nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Strict key/shape comparison with a one-line message naming the first culprits."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shaped = [k for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
    if not (missing or unexpected or shaped):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (first: {', '.join(missing[:3])})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (first: {', '.join(unexpected[:3])})")
    if shaped:
        k = shaped[0]
        parts.append(f"{len(shaped)} mis-shaped (first: {k} {tuple(state[k].shape)} vs model {tuple(expected[k].shape)})")
    raise RsadaptError(f"{where}: weights do not fit {type(module).__name__}: {'; '.join(parts)}")


def load_weights(network: nn.Module, state: Any, where: str = "checkpoint", *, refit: bool = True) -> str | None:
    """Load a state_dict (or a wrapped checkpoint object) strictly, unwrapped. When it does not fit as it
    is, the input convs (declared, else the first ≥ 3-dim weight) are refitted to the network's band
    count — an input conv that differs otherwise is an error naming it — and a key/shape check names
    the first culprits. Returns the refit key, if any."""
    state = dict(unwrap_state_dict(state, where))
    check_finite(state, where)
    try:  # the load hooks (the declared input convs' refit) take it as it is
        network.load_state_dict(state, strict=True)
        return None
    except RuntimeError:
        pass
    fitted = refit_input_convs(state, network.state_dict(), input_convs(network), where) if refit else None
    check_state_dict(network, state, where)
    network.load_state_dict(state, strict=True)
    return fitted
