"""``rsadapt eval`` / ``rsadapt.evaluate``: the JSON schema, numbers equal to rsadapt.metrics recomputed on the
saved TIFF predictions, symmetric colour scales, tiling of large images, one-line errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.evaluate import Evaluator, evaluate
from rsadapt.evaluate.panels import colorize_signed, panel_bounds
from rsadapt.io import read_disparity
from rsadapt.metrics import MetricAccumulator, compute_metrics

from test_predict import _textured_pair, local_arch, local_model  # noqa: F401  (fixture re-export)

DATASET_KEYS = {"epe", "d1", "d1_abs3", "bad0.5", "bad1", "bad2", "bad3", "rmse", "n_images",
                "n_pixels", "image_mean", "per_image", "seconds_per_image"}


class PairList(torch.utils.data.Dataset):
    """In-memory samples in the documented dict layout: raw C×H×W views, disp NaN-invalid, valid mask."""

    def __init__(self, n: int, size: int, shift: int = 3, spec: str = "memory:pairs") -> None:
        self.spec = spec
        self.samples = []
        for i in range(n):
            left, right = _textured_pair(size, size + 8 * i, shift=shift, seed=i)
            disp = np.full((1, *left.shape[:2]), float(shift), np.float32)
            disp[:, : size // 4] = np.nan  # a block without ground truth
            self.samples.append({"left": torch.from_numpy(left.transpose(2, 0, 1).astype(np.float32)),
                                 "right": torch.from_numpy(right.transpose(2, 0, 1).astype(np.float32)),
                                 "disp": torch.from_numpy(disp), "valid": torch.from_numpy(np.isfinite(disp)),
                                 "meta": {"id": f"pair{i}", "city": "X", "sensor": "Y"}})

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


def test_eval_cli_json_schema_and_numbers_recomputed_from_saved_tiffs(tmp_path, us3d_dir):
    spec = f"us3d:{us3d_dir}?crop=96&limit=2"
    rc = main(["eval", "--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image",
               "--dataset", spec, "--json-out", str(tmp_path / "r.json"), "--md", str(tmp_path / "r.md"),
               "--save-pred", str(tmp_path / "pred"), "--quiet"])
    assert rc == 0
    result = json.loads((tmp_path / "r.json").read_text())
    assert set(result) == {"model", "card", "datasets"} and result["card"]["arch"] == "hmsmnet_tiny"
    entry = result["datasets"][spec]
    assert set(entry) == DATASET_KEYS and entry["n_images"] == 2 and len(entry["per_image"]) == 2
    from rsadapt import load_dataset

    dataset = load_dataset(spec)
    folders = [p for p in (tmp_path / "pred").iterdir() if p.is_dir()]
    assert len(folders) == 1
    acc = MetricAccumulator()
    for i, row in enumerate(entry["per_image"]):
        sample = dataset[i]
        assert row["id"] == sample["meta"]["id"]
        pred = read_disparity(folders[0] / f"{row['id']}.tif")
        assert (folders[0] / f"{row['id']}.png").stat().st_size > 0
        gt = sample["disp"][0].numpy()
        again = acc.update(pred, gt, valid=sample["valid"][0].numpy())
        assert again == pytest.approx(compute_metrics(pred, gt))
        for key in ("epe", "d1", "d1_abs3", "bad0.5", "bad1", "bad2", "bad3", "rmse", "n_pixels"):
            assert row[key] == pytest.approx(again[key], rel=1e-6, abs=1e-9), key
    pixel = acc.result()["pixel"]
    for key in ("epe", "d1", "d1_abs3", "bad1", "bad3", "rmse", "n_pixels"):
        assert entry[key] == pytest.approx(pixel[key], rel=1e-6), key
    assert entry["image_mean"]["epe"] == pytest.approx(np.mean([r["epe"] for r in entry["per_image"]]))
    md = (tmp_path / "r.md").read_text()
    assert f"{entry['epe']:.3f}" in md and "image mean" in md


def test_evaluate_api_on_dataset_objects_per_image_and_mean(local_arch):  # noqa: F811 - the fixture imported from test_predict
    model = local_model()
    data = PairList(3, 64)
    result = evaluate(model, [data], max_samples=2)
    entry = result["datasets"]["memory:pairs"]
    assert entry["n_images"] == 2
    for i, row in enumerate(entry["per_image"]):
        s = data[i]
        with torch.inference_mode():
            pred = model(s["left"][None], s["right"][None]).disparity[0, 0].numpy()
        assert row["epe"] == pytest.approx(compute_metrics(pred, s["disp"][0].numpy())["epe"], rel=1e-6)
        assert row["n_pixels"] == 64 * (64 + 8 * i) * 3 // 4 and row["city"] == "X" and row["seconds"] > 0
    # pixel-weighted ≠ image-mean when images differ in size: the weighting is explicit
    weights = np.array([r["n_pixels"] for r in entry["per_image"]], float)
    epes = np.array([r["epe"] for r in entry["per_image"]])
    assert entry["epe"] == pytest.approx(float((weights * epes).sum() / weights.sum()), rel=1e-6)
    assert entry["image_mean"]["epe"] == pytest.approx(float(epes.mean()), rel=1e-6)


def test_large_images_are_tiled_like_the_whole_image(local_arch):  # noqa: F811 - the fixture imported from test_predict
    model = local_model()
    s = PairList(1, 192)[0]
    whole = Evaluator(model).predict(s["left"], s["right"])
    tiled = Evaluator(model, max_whole_pixels=100 * 100, tile=96, overlap=48).predict(s["left"], s["right"])
    assert np.abs(tiled - whole).max() < 0.05


def test_panel_colour_scales_are_symmetric_about_zero():
    from matplotlib import colormaps

    gt = np.array([[-2.0, 1.0], [np.nan, 6.0]])
    pred = np.array([[-8.0, 1.5], [0.0, 5.0]])
    disp_bound, err_bound = panel_bounds(gt, pred)
    assert disp_bound == pytest.approx(max(abs(np.percentile([-2, 1, 6, -8, 1.5, 0, 5], 2)),
                                           abs(np.percentile([-2, 1, 6, -8, 1.5, 0, 5], 98))))
    assert err_bound == pytest.approx(np.percentile([6.0, 0.5, 1.0], 98))
    rgb = colorize_signed(np.array([[0.0, disp_bound, -disp_bound, np.nan]]), disp_bound, "RdBu_r")
    centre = (np.array(colormaps["RdBu_r"](0.5)[:3]) * 255).astype(np.uint8)
    assert (rgb[0, 0] == centre).all()  # 0 sits on the centre of the diverging map
    assert (rgb[0, 1] == (np.array(colormaps["RdBu_r"](1.0)[:3]) * 255).astype(np.uint8)).all()
    assert (rgb[0, 2] == (np.array(colormaps["RdBu_r"](0.0)[:3]) * 255).astype(np.uint8)).all()
    assert (rgb[0, 3] == 128).all()


def test_bad_inputs_are_one_line_errors(tmp_path, capsys, local_arch):  # noqa: F811 - the fixture imported from test_predict
    rc = main(["eval", "--model", str(tmp_path / "missing-model"), "--dataset", "us3d:/nowhere"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("rsadapt: error:")
    rc = main(["eval", "--model", local_arch, "--disp-range", "-8", "8", "--normalization", "image",
               "--dataset", "nosuchkind:abc"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "nosuchkind" in err
    from rsadapt.resolver import resolve_model

    with pytest.raises(RsadaptError, match="model directory not found: .*missing-model"):
        resolve_model(str(tmp_path / "missing-model"))
    with pytest.raises(RsadaptError, match="--disp-range"):
        resolve_model(local_arch)
    s = PairList(1, 32)[0]
    with pytest.raises(RsadaptError, match="differ in shape"):
        Evaluator(local_model()).predict(s["left"], s["right"][:, :, :30])
    with pytest.raises(RsadaptError, match="no dataset"):
        evaluate(local_model(), [])
