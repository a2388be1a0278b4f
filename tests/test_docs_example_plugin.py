"""The docs' example plugin (docs/examples/rsadapt_example_net.py) installed the way a third party
would: a real ``*.dist-info`` with an ``rsadapt`` entry point, found by ``reload_plugins``, listed by
``rsadapt models``, trained by ``run_training`` and reloaded from its final zoo directory."""
import json
import shutil
import sys
from pathlib import Path

import pytest
import torch

import rsadapt
from rsadapt.cli.main import main

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "rsadapt_example_net.py"
MODULE = "rsadapt_example_net"

CONFIG = {
    "model": {"arch": "example_corr"},
    "adapter": {"disp_range": [-16, 16], "normalization": "image"},
    "data": {"train": "synth:us-suburban+wv3:8:0?size=64", "val": "synth:us-suburban+wv3:2:7000?size=64",
             "test": [], "crop": [48, 48], "batch_size": 2, "flip": False, "jitter": False},
    "manner": "supervised",
    "optim": {"preset": "custom", "lr": 3e-3},
    "epochs": 2,
    "seed": 0,
    "early_stop": {"criterion": "val_loss", "patience": 0},
    "log": {"quiet": True, "curves": False},
}


@pytest.fixture(scope="module")
def example_installed(tmp_path_factory):
    site = tmp_path_factory.mktemp("site")
    shutil.copy(EXAMPLE, site / f"{MODULE}.py")
    info = site / "rsadapt_example_net-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: rsadapt-example-net\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text(f"[rsadapt]\nexample = {MODULE}\n")
    sys.path.insert(0, str(site))
    try:
        rsadapt.reload_plugins()
        yield site
    finally:
        # restore sys.path before reloading so the real plugins come back without the example
        sys.path.remove(str(site))
        sys.modules.pop(MODULE, None)
        rsadapt.reload_plugins()


@pytest.fixture(scope="module")
def trained(example_installed, tmp_path_factory):
    from rsadapt.train import run_training

    return run_training(CONFIG, tmp_path_factory.mktemp("train") / "example", quiet=True)


def test_entry_point_registers_example_corr(example_installed, capsys):
    assert "example_corr" in rsadapt.list_models()
    infos = {p.name: p for p in rsadapt.list_plugins()}
    assert infos["example"].status == "loaded" and infos["example"].version == "0.1.0"
    capsys.readouterr()
    assert main(["models", "example*", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["example_corr"]
    assert rows[0]["plugin"] == "example" and rows[0]["default_range"] == [-32, 32]
    assert main(["models", "example*"]) == 0
    assert "docs example: correlation + soft-argmin" in capsys.readouterr().out


def test_example_net_follows_the_sign_convention(example_installed):
    # a right view that is the left shifted by +5 px means d = -5 (x_right = x_left - d)
    torch.manual_seed(0)
    net = rsadapt.create_model("example_corr", disp_range=(-8, 8), in_chans=1)
    with torch.no_grad():  # hand-set weights: identity features, no aggregation, sharp softmax
        for conv in (m for m in net.features if isinstance(m, torch.nn.Conv2d)):
            conv.weight.zero_()
            conv.bias.zero_()
        net.features[0].weight[:, 0, 1, 1] = 1.0
        net.features[2].weight[:, :, 1, 1] = torch.eye(16)
        net.features[4].weight[:, :, 1, 1] = torch.eye(16) * 20.0
        net.aggregate.weight.zero_()
        net.aggregate.weight[0, 0, 1, 1] = 1.0
        net.aggregate.bias.zero_()
    # sparse vertical lines spaced wider than the range: exactly one candidate matches at each line
    left = torch.zeros(1, 1, 16, 64)
    left[..., [10, 30, 50]] = 1.0
    right = torch.roll(left, shifts=4, dims=-1)  # right pixel x+4 shows left pixel x: d = -4
    out = net.eval()(left, right)
    assert out.disparity.shape == (1, 1, 16, 64)
    half = out.multiscale[0]
    assert half.scale == 2 and half.disparity.shape == (1, 1, 8, 32)
    at_lines = half.disparity[0, 0, :, [5, 15, 25]]  # full-res columns 10, 30, 50
    assert torch.allclose(at_lines, torch.full_like(at_lines, -4.0), atol=1e-3)
    # the mirror image (right shifted the other way) gives the opposite sign
    flipped = net(left, torch.roll(left, shifts=-6, dims=-1)).multiscale[0].disparity[0, 0, :, [5, 15, 25]]
    assert torch.allclose(flipped, torch.full_like(flipped, 6.0), atol=1e-3)


def test_example_plugin_trains_and_reloads_from_final_dir(trained):
    rows = trained.history
    assert [r["step"] for r in rows] == [0, 4, 8] and trained.steps == 8  # 8 pairs / batch 2 × 2 epochs
    # held-out synthetic pairs (seed 7000), never trained on: every epoch lowers the EPE
    assert rows[0]["epe"] > rows[1]["epe"] > rows[2]["epe"]
    assert rows[2]["epe"] < 0.95 * rows[0]["epe"] and rows[2]["val_loss"] < rows[0]["val_loss"]
    assert trained.best_step == 8

    from rsadapt.zoo import load_model, verify_dir

    card = verify_dir(trained.final_dir)
    assert card.arch == "example_corr" and card.training.manner == "supervised"
    assert card.disp_range == [-16, 16] and card.metrics["selected_step"] == 8
    assert card.metrics["val"]["epe"] == pytest.approx(rows[2]["epe"])
    model = load_model("local-dir:" + str(trained.final_dir)).eval()
    sample = rsadapt.load_dataset("synth:us-suburban+wv3:1:7000?size=64")[0]
    left, right = sample["left"][None], sample["right"][None]
    from rsadapt.train.checkpoint import load_weights

    # the final dir holds exactly the selected weights the run wrote to best.safetensors
    assert trained.best_path is not None and trained.best_path.is_file()
    reference = load_model("local-dir:" + str(trained.final_dir), pretrained=False)
    load_weights(reference, trained.best_path)
    with torch.no_grad():
        pred = model(left, right).disparity
        ref = reference.eval()(left, right).disparity
    assert torch.isfinite(pred).all() and pred.shape == (1, 1, 64, 64)
    assert torch.allclose(pred, ref, atol=1e-5)
    assert pred.min() >= -16 and pred.max() <= 16  # soft-argmin over the card's range
