"""Every model shipped in zoo/: its card validates, its hash matches, it loads strictly, runs on a small
crop, and beats a zero prediction on a held-out synthetic pair of its pretraining domain."""
import numpy as np
import pytest
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.metrics import compute_metrics


def _builtin_tags():
    return sorted(t for t in zoo.list_tags() if zoo.resolve(t).parent == zoo.builtin_zoo_dir())


TAGS = _builtin_tags()


def test_the_zoo_ships_one_synthetic_model_per_published_family():
    families = {rsadapt.ModelCard.load(zoo.resolve(t) / "card.json").arch.split("_")[0] for t in TAGS}
    assert {"cfnet", "hmsmnet", "pasmnet"} <= families, TAGS


@pytest.mark.parametrize("tag", TAGS)
def test_zoo_model_loads_strictly_and_beats_zero(tag):
    card = zoo.verify_dir(zoo.resolve(tag))
    assert card.name == tag and card.training.manner in ("pretrain", "supervised", "unsupervised")
    model = rsadapt.create_model(tag, pretrained=True).eval()
    assert tuple(model.disp_range) == tuple(card.disp_range)
    # a held-out seed of the 3-band pretraining mix, small crop
    sample = rsadapt.load_dataset("synth:us-suburban,industrial+wv3:1:777123?size=96")[0]
    with torch.inference_mode():
        pred = model(sample["left"][None], sample["right"][None]).disparity
    assert pred.shape == (1, 1, 96, 96) and torch.isfinite(pred).all()
    gt = sample["disp"][0].numpy()
    model_epe = compute_metrics(pred[0, 0].numpy(), gt)["epe"]
    zero_epe = compute_metrics(np.zeros_like(gt), gt)["epe"]
    assert model_epe < 0.6 * zero_epe, (tag, model_epe, zero_epe)
