"""`rsadapt zoo publish`: fp16 storage, metrics measured on the stored weights, card + hash consistent."""
import json

import pytest

import rsadapt
from rsadapt import zoo
from rsadapt.card import Training
from rsadapt.cli.main import main
from rsadapt.evaluate import evaluate

SPEC = "synth:rural+wv3:2:4242?size=64"


@pytest.fixture
def trained_dir(tmp_path):
    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                          normalization="image")
    return rsadapt.save_pretrained(model, tmp_path / "run" / "final",
                                   training=Training(data=["synth:us-suburban+wv3:4:0"], manner="supervised"),
                                   metrics={"selected_step": 3, "val": {"epe": 9.0}, "test": {"x": {"epe": 1.0}}})


def test_publish_stores_fp16_and_records_metrics_of_the_stored_weights(trained_dir, tmp_path, capsys):
    zoo_dir = tmp_path / "zoo"
    assert main(["zoo", "publish", str(trained_dir), "--tag", "unit", "--zoo", str(zoo_dir),
                 "--dataset", SPEC, "--manner", "pretrain", "--recipe", "zoo/recipes/x.json"]) == 0
    target = zoo_dir / "hmsmnet_tiny.unit"
    assert capsys.readouterr().out.strip() == str(target)
    card = zoo.verify_dir(target)
    assert card.weights.dtype == "float16" and card.training.manner == "pretrain"
    assert card.training.recipe == "zoo/recipes/x.json" and card.name == "hmsmnet_tiny.unit"
    assert card.metrics["train_history"] == {"selected_step": 3, "val": {"epe": 9.0}}
    fresh = evaluate(rsadapt.create_model(f"local-dir:{target}", pretrained=True), [SPEC])
    assert card.metrics[SPEC]["epe"] == pytest.approx(fresh["datasets"][SPEC]["epe"], rel=1e-6)
    assert card.metrics[SPEC]["n_images"] == 2
    json.loads((target / "card.json").read_text())  # strict JSON


def test_publish_refuses_a_foreign_folder(trained_dir, tmp_path, capsys):
    (tmp_path / "zoo" / "hmsmnet_tiny.unit").mkdir(parents=True)
    (tmp_path / "zoo" / "hmsmnet_tiny.unit" / "notes.txt").write_text("mine")
    assert main(["zoo", "publish", str(trained_dir), "--tag", "unit", "--zoo", str(tmp_path / "zoo")]) == 2
    assert "is not a zoo model folder" in capsys.readouterr().err
    assert (tmp_path / "zoo" / "hmsmnet_tiny.unit" / "notes.txt").read_text() == "mine"


def test_republishing_a_zoo_model_keeps_its_training_record_flat(tmp_path):
    from rsadapt.zoo_publish import publish

    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    first = publish(rsadapt.save_pretrained(model, tmp_path / "run_final"), tmp_path / "zoo1", tag="a")
    record = rsadapt.ModelCard.load(first / "card.json").metrics["train_history"]
    again = publish(first, tmp_path / "zoo2", tag="a")
    assert rsadapt.ModelCard.load(again / "card.json").metrics["train_history"] == record
