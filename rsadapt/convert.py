"""Checkpoint conversion: the authors' ``.ckpt``/``.tar``/``.pth``, Keras ``.h5`` (or an rsadapt safetensors file) →
an adapted rsadapt model directory (``model.safetensors`` + ``card.json``).

Pickles are read with ``torch.load(weights_only=True)`` only: a file that needs arbitrary code to
unpickle is refused. Training scripts wrap the weights as ``{"model": sd}`` or ``{"state_dict": sd}``
and DataParallel prefixes every key with ``module.``; both are undone. A 3-band first convolution is
fitted to ``in_chans`` bands as timm's ``adapt_input_conv`` does (sum for 1 band; repeat and rescale
otherwise) on the declared input conv(s) only (``Capabilities.first_conv`` or ``network.first_conv``,
else the first ≥ 3-dim weight; see :mod:`rsadapt.nn.weights`); any other shape mismatch is an error
naming the key.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from .card import Training
from .errors import RsadaptError
from .nn.weights import load_weights, read_checkpoint
from .nn.keras import is_keras_file, keras_state_dict, read_keras_weights
from .zoo import save_pretrained


def load_converted(network, state: dict, where: str) -> str | None:
    """Strict load after refitting the declared input conv(s) to the network's band count (an input
    conv that differs otherwise is an error naming it). Returns the refit key, if any."""
    return load_weights(network, state, where)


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
    keras = read_keras_weights(src) if is_keras_file(src) else None  # read before building: a bad file fails fast
    state = read_checkpoint(src) if keras is None else None
    model = adapt(arch, disp_range=disp_range, stats=stats, normalization=normalization, in_chans=in_chans,
                  bit_depth=bit_depth, **arch_kwargs)
    if keras is not None:
        state = keras_state_dict(model.network, src, weights=keras)
    fitted = load_converted(model.network, state, str(src))
    note = f"converted from {Path(src).name}" + (f" (input conv {fitted} refit to {in_chans} bands)" if fitted else "")
    model.card.license = "the source checkpoint's terms (converted by rsadapt convert; not rsadapt's to grant)"
    return save_pretrained(model, out, tag=tag or "", training=Training(manner="converted"), source=note)
