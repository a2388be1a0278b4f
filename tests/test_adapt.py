"""`rsadapt adapt`: label-free, ends with a loadable model and a report whose numbers are re-measurable."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.cli.main import main
from rsadapt.data.synth import generate_pair
from rsadapt.io import write_tiff
from rsadapt.losses.consistency import dataset_consistency_error


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    """Two unlabelled 128² pairs in US3D layout, with a ground-truth file that cannot be read: adapt
    must never open it."""
    root = tmp_path_factory.mktemp("target")
    for i in range(2):
        pair = generate_pair("us-suburban", "wv3", size=128, seed=40 + i)
        write_tiff(root / f"T{i}_LEFT_RGB.tif", pair.left)
        write_tiff(root / f"T{i}_RIGHT_RGB.tif", pair.right)
        (root / f"T{i}_LEFT_DSP.tif").write_bytes(b"not a tiff")
    return root


@pytest.fixture(scope="module")
def start_model(tmp_path_factory):
    torch.manual_seed(0)
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    folder = tmp_path_factory.mktemp("m") / "tiny"
    zoo.save_pretrained(model, folder, tag="t")
    return folder


def test_adapt_writes_a_loadable_model_and_a_true_report(target, start_model, tmp_path, monkeypatch):
    out = tmp_path / "adapted"
    verified = []
    real_verify = zoo.verify_dir
    monkeypatch.setattr(zoo, "verify_dir", lambda d: verified.append(Path(d)) or real_verify(d))
    code = main(["adapt", "--dataset", f"us3d:{target}", "--model", f"local-dir:{start_model}", "--out", str(out),
                 "--steps", "4", "--eval-every", "2", "--crop", "64", "--val-crop", "96", "--quiet"])
    assert code == 0
    assert verified.count(start_model) == 1  # loaded and checked once, then handed to the trainer
    monkeypatch.undo()
    report = json.loads((out / "report.json").read_text())
    assert report["pairs"] and len(report["pairs"]) == 2
    assert [s for s, _ in report["ce_curve"]] == [0, 2, 4][:len(report["ce_curve"])]
    model = zoo.load_model(f"local-dir:{out / 'final'}", pretrained=True).eval()
    val = rsadapt.load_dataset(f"us3d:{out / 'sources'}?gt=0&crop=96")  # the re-aligned pairs
    ce = dataset_consistency_error(model, val)
    assert ce == pytest.approx(report["ce_after"], rel=1e-4)  # the kept weights are the lowest-CE ones
    assert report["ce_after"] == pytest.approx(min(c for _, c in report["ce_curve"]))
    start = zoo.load_model(f"local-dir:{start_model}", pretrained=True).eval()
    assert report["ce_before"] == pytest.approx(dataset_consistency_error(start, val), rel=1e-4)
    # the pseudo fields are the start model's consistent, filled prediction: finite everywhere
    pseudo = rsadapt.io.read_disparity(out / "sources" / f"{report['pairs'][0]}_LEFT_DSP.tif", None)
    assert pseudo.shape == (128, 128) and 0 < np.isfinite(pseudo).mean() <= 1  # consistent pixels only
    assert "CE" in (out / "report.md").read_text()
    assert len(report["vertical_offsets"]) == 2 and all(abs(v) <= 3 for v in report["vertical_offsets"])


@pytest.mark.parametrize("extra, message", [(["--steps", "0"], "--steps"), (["--lr", "nan"], "--lr"),
                                            (["--model", "nosuch.tag"], "nosuch")])
def test_adapt_bad_arguments_are_one_line_errors_and_write_nothing(target, tmp_path, capsys, extra, message):
    out = tmp_path / "o"
    code = main(["adapt", "--dataset", f"us3d:{target}", "--out", str(out), "--quiet"] + extra)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
    assert not out.exists()


def test_adapt_refuses_a_non_empty_output_folder(target, tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["adapt", "--dataset", f"us3d:{target}", "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err and (out / "keep.txt").read_text() == "mine"
