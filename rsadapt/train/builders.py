"""Build what a resolved config names: datasets, the adapted model, the loss, the optimiser and the
learning-rate schedule."""
from __future__ import annotations

import math
from typing import Any

import torch

from ..errors import RsadaptError


def build_datasets(cfg: dict[str, Any]):
    """(train, val) datasets; ``val`` is the training set without augmentation when ``data.val`` is null."""
    from ..api import load_dataset

    train = load_dataset(cfg["data"]["train"])
    val = load_dataset(cfg["data"]["val"]) if cfg["data"]["val"] else train
    if len(train) == 0:
        raise RsadaptError(f"data.train {cfg['data']['train']!r}: the dataset is empty")
    return train, val


def _band_count(dataset) -> int:
    bands = getattr(dataset, "bands", None)
    return int(bands) if bands else int(dataset[0]["left"].shape[0])


def build_model(cfg: dict[str, Any], train_set, *, quiet: bool = True) -> torch.nn.Module:
    """The SatelliteModel to train: a fresh architecture adapted per ``adapter``, or a zoo tag / local
    dir loaded with its weights (re-adapted when ``adapter`` asks for another range or normalisation)."""
    from .. import resolver
    from ..adapter import adapt, compute_stats

    arch = cfg["model"]["arch"]
    adapter = cfg["adapter"]

    def stats_for(normalization: str):
        if adapter["stats"]:
            return adapter["stats"]
        if normalization == "dataset":
            # the training set's own statistics: what normalization='dataset' means without a file
            return compute_stats(train_set, max_samples=256, progress=not quiet, source=cfg["data"]["train"])
        return None

    if resolver.parse(arch).kind != "arch":
        # the training set's band count: a 3-band model fine-tuned on 1-band pairs has its input convs refitted
        model = resolver.load_trained(arch, pretrained=cfg["model"]["pretrained"], disp_range=adapter["disp_range"],
                                      in_chans=_band_count(train_set), **cfg["model"]["kwargs"])
        card = model.card
        if adapter["stats"] or (adapter["normalization"] or card.normalization.mode) != card.normalization.mode:
            # another normalisation than the card's: re-wrap the loaded network (its weights are kept)
            normalization = adapter["normalization"] or card.normalization.mode
            model = adapt(model.network, disp_range=tuple(card.disp_range), stats=stats_for(normalization),
                          normalization=normalization, range_strategy=card.range_strategy, in_chans=card.in_chans,
                          tag=card.tag)
        return model
    from ..api import model_entry

    entry = model_entry(arch)
    disp_range = adapter["disp_range"] or list(entry.capabilities.default_range)
    normalization = adapter["normalization"] or "dataset"
    return adapt(arch, disp_range=tuple(disp_range), stats=stats_for(normalization), normalization=normalization,
                 in_chans=_band_count(train_set), **cfg["model"]["kwargs"])


def build_loss_fn(cfg: dict[str, Any], model):
    from ..losses import build_loss

    card = getattr(model, "card", None)
    return build_loss(cfg["manner"], arch=getattr(card, "arch", None), **cfg["loss"])


def build_optimizer(cfg: dict[str, Any], model: torch.nn.Module) -> torch.optim.Optimizer:
    optim = cfg["optim"]
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise RsadaptError(f"model {cfg['model']['arch']!r} has no trainable parameter")
    return torch.optim.Adam(params, lr=optim["lr"], betas=tuple(optim["betas"]), weight_decay=optim["weight_decay"])


def learning_rate(cfg: dict[str, Any], epoch: int) -> float:
    """Learning rate of 0-based ``epoch``: constant, or ``lr * gamma ** (epoch // step_size)`` floored at
    ``min_lr`` (a pure function of the epoch, so a resumed run needs no scheduler object)."""
    optim = cfg["optim"]
    if optim["schedule"] == "constant":
        return float(optim["lr"])
    decayed = optim["lr"] * optim["gamma"] ** (epoch // optim["step_size"])
    return float(max(optim["min_lr"], decayed)) if math.isfinite(decayed) else float(optim["min_lr"])
