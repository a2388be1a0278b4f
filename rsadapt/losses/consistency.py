"""The consistency criterion CE: a ground-truth-free measure of a stereo model, used to stop
unsupervised adaptation.

CE = mean_valid |d_l(x) − d_r(x − d_l(x))| + mean_valid |d_r(x) − d_l(x + d_r(x))|

(the study's criterion written in this project's sign convention). Each term averages over the pixels
of its own view where the other view is sampled inside the frame and both values are finite.
"""
from __future__ import annotations

import torch

from ..errors import RsadaptError
from .warping import lr_difference, rl_difference


def _consistency_sums(d_left, d_right, valid_left=None, valid_right=None):
    """(Σ|lr|, n_lr, Σ|rl|, n_rl) as float64 Python numbers."""
    sums = []
    for diff_fn, valid in ((lr_difference, valid_left), (rl_difference, valid_right)):
        diff, defined = diff_fn(d_left, d_right)
        if valid is not None:
            defined = defined & valid.to(torch.bool)
        sums.append(float(diff.abs()[defined].double().sum()))
        sums.append(int(defined.sum()))
    return sums


def _split_valid(valid):
    if valid is None:
        return None, None
    if isinstance(valid, (tuple, list)):
        if len(valid) != 2:
            raise RsadaptError("valid must be one mask or a (valid_left, valid_right) pair")
        return valid[0], valid[1]
    return valid, valid


def consistency_error(d_left: torch.Tensor, d_right: torch.Tensor, valid=None) -> torch.Tensor:
    """CE of one batch (B×1×H×W disparities; ``valid`` one mask for both views or a pair)."""
    if d_left.shape != d_right.shape or d_left.dim() != 4:
        raise RsadaptError(f"consistency_error: need two B×1×H×W maps of one shape, got {tuple(d_left.shape)} "
                           f"and {tuple(d_right.shape)}")
    valid_left, valid_right = _split_valid(valid)
    total = d_left.new_zeros(())
    for diff_fn, mask in ((lr_difference, valid_left), (rl_difference, valid_right)):
        diff, defined = diff_fn(d_left, d_right)
        if mask is not None:
            defined = defined & mask.to(torch.bool)
        if bool(defined.any()):
            total = total + diff.abs()[defined].mean()
    return total


def image_data_mask(image: torch.Tensor) -> torch.Tensor:
    """B×1×H×W: pixels that hold data (finite, not 0 in every band: black borders are not data)."""
    return torch.isfinite(image).all(dim=1, keepdim=True) & (image != 0).any(dim=1, keepdim=True)


@torch.no_grad()
def dataset_consistency_error(model, dataset, *, batch_size: int = 1, device: str | torch.device = "cpu",
                              max_samples: int | None = None) -> float:
    """Pixel-weighted CE over a dataset; reads only the images (never ``disp``)."""
    from torch.utils.data import DataLoader, Subset

    if max_samples is not None:
        dataset = Subset(dataset, range(min(int(max_samples), len(dataset))))
    if len(dataset) == 0:
        raise RsadaptError("dataset_consistency_error: the dataset is empty")
    was_training = model.training
    model.eval()
    sums = [0.0, 0, 0.0, 0]
    try:
        loader = DataLoader(dataset, batch_size=batch_size, shuffle=False,
                            collate_fn=lambda items: {k: torch.stack([it[k] for it in items]) for k in ("left", "right")})
        for batch in loader:
            left, right = batch["left"].to(device), batch["right"].to(device)
            d_left = model(left, right).disparity
            d_right = model.predict_right(left, right).disparity
            part = _consistency_sums(d_left, d_right, image_data_mask(left), image_data_mask(right))
            sums = [a + b for a, b in zip(sums, part)]
    finally:
        model.train(was_training)
    lr = sums[0] / sums[1] if sums[1] else 0.0
    rl = sums[2] / sums[3] if sums[3] else 0.0
    if not sums[1] and not sums[3]:
        raise RsadaptError("dataset_consistency_error: no pixel with data in the dataset")
    return lr + rl
