"""`rsadapt train` end to end on stand-ins (tests/test_train_support.py): supervised learning, the
consistency early stop from a pretrained model, NaN handling, logs, checkpoints, the final zoo dir."""
import csv
import json
import math

import pytest
import torch

import test_train_support as S
from test_train_support import standin_plugin  # noqa: F401  (module fixture)
from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.train import TrainingDiverged, resolve_config, run_training
from rsadapt.train.builders import learning_rate
from rsadapt.train.checkpoint import list_checkpoints
from rsadapt.train.logs import read_metrics

pytestmark = pytest.mark.usefixtures("standin_plugin")

SUPERVISED = S.base_config(manner="supervised", loss={}, epochs=3, data__train="standin:16?size=32&seed=1",
                           data__val="standin:4?size=32&seed=2", data__batch_size=4,
                           data__test=["standin:2?size=32&seed=5"],
                           optim={"preset": "custom", "lr": 3e-2}, log={"quiet": True, "curves": True})


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("train") / "supervised"
    return run_training(SUPERVISED, run_dir, quiet=True)


def test_supervised_run_lowers_epe_on_held_out_set(pretrained):
    rows = pretrained.history
    assert [r["step"] for r in rows] == [0, 4, 8, 12]  # 16 samples / batch 4 = 4 steps per epoch
    assert rows[-1]["epe"] < 0.5 * rows[0]["epe"]      # held-out seed-2 pairs, never trained on
    assert rows[-1]["d1"] < rows[0]["d1"]
    assert all(b["loss"] < a["loss"] for a, b in zip(rows[1:], rows[2:]))
    # the logs hold exactly the history
    assert read_metrics(pretrained.run_dir) == json.loads(json.dumps(rows))
    with open(pretrained.run_dir / "metrics.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [int(r["step"]) for r in table] == [0, 4, 8, 12]
    assert math.isclose(float(table[-1]["epe"]), rows[-1]["epe"], rel_tol=1e-9)
    assert (pretrained.run_dir / "curves.png").stat().st_size > 5000
    # the resolved config is saved and is the one trained with
    assert json.loads((pretrained.run_dir / "config.json").read_text()) == resolve_config(SUPERVISED)


def test_final_dir_is_a_zoo_model_with_measured_metrics(pretrained):
    from rsadapt.zoo import load_model, verify_dir

    card = verify_dir(pretrained.final_dir)  # sha256 of the weights checked
    best_row = min(pretrained.history, key=lambda r: r["val_loss"])  # supervised: val-loss criterion
    assert pretrained.best_step == best_row["step"] == card.metrics["selected_step"]
    assert card.metrics["val"]["epe"] == pytest.approx(best_row["epe"])
    assert card.training.manner == "supervised" and card.training.steps == 12
    assert card.training.config == resolve_config(SUPERVISED)
    model = load_model(str(pretrained.final_dir)).eval()
    sample = S.StandinDataset(4, 32, 2)[0]
    with torch.no_grad():
        pred = model(sample["left"][None], sample["right"][None]).disparity
    from rsadapt.metrics import MetricAccumulator, compute_metrics

    assert compute_metrics(pred, sample["disp"][None])["epe"] < 0.5 * pretrained.history[0]["epe"]
    # the test set of data.test, measured on the selected weights and recorded in the card
    acc = MetricAccumulator()
    with torch.no_grad():
        for s in (S.StandinDataset(2, 32, 5)[i] for i in range(2)):
            acc.update(model(s["left"][None], s["right"][None]).disparity, s["disp"][None], valid=s["valid"][None])
    measured = card.metrics["test"]["standin:2?size=32&seed=5"]
    assert measured["epe"] == pytest.approx(acc.result()["pixel"]["epe"], rel=1e-6)
    assert measured["d1"] == pytest.approx(acc.result()["pixel"]["d1"], abs=1e-9) and "ce" in measured


def test_unsupervised_from_pretrained_stops_when_ce_rises(pretrained, tmp_path):
    from rsadapt.losses import dataset_consistency_error
    from rsadapt.train.checkpoint import load_weights

    cfg = S.base_config(model={"arch": str(pretrained.final_dir)}, epochs=6, data__train="standin:8?size=32&seed=3",
                        data__val="standin:2?size=32&seed=4", optim={"preset": "custom", "lr": 3e-2})
    result = run_training(cfg, tmp_path / "unsup", quiet=True)
    rows = read_metrics(tmp_path / "unsup")
    ce = [r["ce"] for r in rows]
    assert result.stop_reason == "consistency_rise" and result.stop_epoch < 6
    # patience 0: CE fell at every evaluation until the first rise, which stopped the run
    assert all(b < a for a, b in zip(ce[:-2], ce[1:-1])) and ce[-1] >= ce[-2]
    best = min(rows, key=lambda r: r["ce"])
    assert result.best_step == best["step"] and [r["step"] for r in rows if r["best"]][-1] == best["step"]
    # best.safetensors holds the weights of the lowest-CE evaluation: measure them again
    from rsadapt.zoo import load_model

    model = load_model(str(pretrained.final_dir))
    load_weights(model, result.best_path)
    again = dataset_consistency_error(model, S.StandinDataset(2, 32, 4))
    assert again == pytest.approx(best["ce"], abs=1e-9)
    assert again < ce[-1]
    # EPE/D1 were logged beside CE (the validation pairs have ground truth)
    assert all("epe" in r and "d1" in r for r in rows)


def test_patience_tolerates_rises(pretrained, tmp_path):
    cfg = S.base_config(model={"arch": str(pretrained.final_dir)}, epochs=3, data__train="standin:8?size=32&seed=3",
                        data__val="standin:2?size=32&seed=4", optim={"preset": "custom", "lr": 1e-1},
                        early_stop={"patience": 5})
    result = run_training(cfg, tmp_path / "patient", quiet=True)
    assert result.stop_reason == "epochs" and result.stop_epoch == 3
    assert result.history[1]["ce"] > result.history[0]["ce"]  # the rise that patience 0 stops on


class _NanAtCall:
    """The real unsupervised loss, returning NaN at its n-th training call."""

    def __init__(self, n):
        from rsadapt.losses import build_loss

        self.inner, self.n, self.calls = build_loss("unsupervised", occlusion_tau=[1.0], census_patch=3), n, 0

    def __call__(self, model, batch):
        result = self.inner(model, batch)
        if model.training:
            self.calls += 1
            if self.calls == self.n:
                result.total = result.total * float("nan")
        return result


def test_nan_loss_stops_naming_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
    cfg = S.base_config(checkpoint={"every_steps": 1, "keep_last": 10})
    with pytest.raises(TrainingDiverged) as info:
        run_training(cfg, tmp_path / "nan", quiet=True, loss_fn=_NanAtCall(3))
    message = str(info.value)
    assert "non-finite training loss (nan) at step 3 (epoch 1, batch 3)" in message and "\n" not in message
    assert "step_00000002.json" in message
    assert list_checkpoints(tmp_path / "nan") == [1, 2]


def test_cli_exits_non_zero_on_divergence(tmp_path, capsys):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(S.base_config(manner="supervised", loss={}, optim={"preset": "custom", "lr": 1e12})))
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rsadapt: error: non-finite training loss") and " at step " in err
    assert err.count("\n") == 1


def test_step_evaluation_checkpoint_rotation_and_no_overwrite(tmp_path):
    cfg = S.base_config(manner="supervised", loss={}, epochs=1, steps_per_epoch=6, early_stop={"criterion": "none",
                        "every_steps": 2, "eval_at_start": False}, checkpoint={"every_steps": 1, "keep_last": 2})
    result = run_training(cfg, tmp_path / "run", quiet=True)
    assert [r["step"] for r in result.history] == [2, 4, 6]
    assert [r["epoch_float"] for r in result.history] == [pytest.approx(1 / 3), pytest.approx(2 / 3), 1.0]
    assert list_checkpoints(tmp_path / "run") == [5, 6]
    assert result.best_path is None and result.stop_reason == "epochs"
    with pytest.raises(RsadaptError, match="already holds a run; pass --resume"):
        run_training(cfg, tmp_path / "run", quiet=True)
    with pytest.raises(RsadaptError, match=r"--resume with a different config \(changed: seed\)"):
        run_training({**cfg, "seed": 9}, tmp_path / "run", resume=True, quiet=True)


def test_study_learning_rate_presets():
    cfg = resolve_config({"model": {"arch": "x"}, "data": {"train": "y:z"}, "optim": {"preset": "scratch"}})
    lrs = [learning_rate(cfg, e) for e in range(0, 60, 5)]
    assert lrs[:4] == [1e-4, 5e-5, 2.5e-5, 1.25e-5]
    assert lrs[-1] == 1e-7 and min(lrs) == 1e-7  # floored, never below
    fine = resolve_config({"model": {"arch": "x"}, "data": {"train": "y:z"}})
    assert {learning_rate(fine, e) for e in range(30)} == {1e-6}


def test_real_network_and_synthetic_data_through_the_cli(tmp_path, capsys):
    """hmsmnet_tiny (BatchNorm, multi-scale outputs) on the synthetic generator, via `rsadapt train`:
    the final zoo dir reloads with its BN statistics and reproduces the EPE its card records."""
    pytest.importorskip("rsadapt.data.synth.dataset", reason="synthetic generator not built in this checkout")
    import rsadapt
    from rsadapt.metrics import MetricAccumulator
    from rsadapt.zoo import load_model

    assert "hmsmnet_tiny" in rsadapt.list_models(), "hmsmnet plugin not registered"
    val_spec = "synth:us-suburban+wv3:2:100?size=64"
    cfg = {"model": {"arch": "hmsmnet_tiny"}, "adapter": {"disp_range": [-16, 16]},
           "data": {"train": "synth:us-suburban+wv3:4:0?size=64", "val": val_spec, "crop": [64, 64], "batch_size": 2},
           "manner": "supervised", "optim": {"preset": "custom", "lr": 1e-3}, "epochs": 1, "device": "cpu"}
    path = tmp_path / "c.json"
    path.write_text(json.dumps(cfg))
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    card = rsadapt.ModelCard.load(tmp_path / "run" / "final" / "card.json")
    assert card.arch == "hmsmnet_tiny" and card.normalization.mode == "dataset" and card.normalization.mean
    model = load_model(str(tmp_path / "run" / "final")).eval()
    acc = MetricAccumulator()
    ds = rsadapt.load_dataset(val_spec)
    with torch.no_grad():
        for i in range(len(ds)):
            s = ds[i]
            acc.update(model(s["left"][None], s["right"][None]).disparity, s["disp"][None], valid=s["valid"][None])
    assert acc.result()["pixel"]["epe"] == pytest.approx(card.metrics["val"]["epe"], rel=1e-5)
