"""Config schema of `rsadapt train`: defaults, presets, overrides, one-line errors naming the key."""
import json

import pytest

from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.train.config import SCHEMA, config_hash, defaults, describe, resolve_config

MINIMAL = {"model": {"arch": "hmsmnet_tiny"}, "data": {"train": "synth:us-suburban+wv3:8:0?size=128"}}


def test_defaults_and_presets_are_filled():
    cfg = resolve_config(MINIMAL)
    assert cfg["data"]["crop"] == [512, 512] and cfg["data"]["num_workers"] == 0
    assert cfg["optim"]["lr"] == 1e-6 and cfg["optim"]["schedule"] == "constant"  # finetune preset
    assert cfg["early_stop"] == {"criterion": "consistency", "patience": 0, "min_delta": 0.0, "every_steps": None,
                                 "eval_at_start": True}
    scratch = resolve_config(MINIMAL, ["optim.preset=scratch"])["optim"]
    assert (scratch["lr"], scratch["schedule"], scratch["step_size"], scratch["gamma"], scratch["min_lr"]) == \
        (1e-4, "step", 5, 0.5, 1e-7)
    assert resolve_config(MINIMAL, ["manner=supervised"])["early_stop"]["criterion"] == "val_loss"
    # every schema leaf is documented and present in the defaults
    assert len(describe()) == sum(len(v) if isinstance(v, dict) else 1 for v in SCHEMA.values())
    assert set(defaults()) == set(SCHEMA)


def test_resolution_is_idempotent_and_hash_tracks_content():
    cfg = resolve_config(MINIMAL)
    assert resolve_config(cfg) == cfg
    assert config_hash(resolve_config(cfg)) == config_hash(cfg)
    assert config_hash(resolve_config(MINIMAL, ["seed=1"])) != config_hash(cfg)
    assert json.loads(json.dumps(cfg)) == cfg  # plain JSON


def test_overrides_are_json_with_string_fallback():
    cfg = resolve_config(MINIMAL, ["optim.lr=1e-4", "data.batch_size=2", "data.val=standin:2",
                                   "loss.smoothness=0.5", "model.kwargs={\"width\": 4}", "data.crop=[64, 96]"])
    assert cfg["optim"]["lr"] == 1e-4 and cfg["data"]["batch_size"] == 2
    assert cfg["data"]["val"] == "standin:2" and cfg["loss"] == {"smoothness": 0.5}
    assert cfg["model"]["kwargs"] == {"width": 4} and cfg["data"]["crop"] == [64, 96]
    assert resolve_config(MINIMAL, ["optim.lr=1"])["optim"]["lr"] == 1.0  # int accepted for a float, stored as float


@pytest.mark.parametrize("user, overrides, needle", [
    ({"modle": {}}, [], "'modle'"),
    ({"model": {"arch": "x", "kwarg": {}}}, [], "'model.kwarg'"),
    ({}, ["optim.learning_rate=1"], "'optim.learning_rate'"),
    ({"data": {"batch_size": "2"}}, [], 'data.batch_size must be int, got "2"'),
    ({"data": {"batch_size": 0}}, [], "data.batch_size must be > 0, got 0"),
    ({"data": {"flip": 1}}, [], "data.flip must be bool, got 1"),
    ({"epochs": True}, [], "epochs must be int, got true"),
    ({"manner": "semi"}, [], 'manner must be one of supervised, unsupervised, unsupervised_attention, got "semi"'),
    ({"adapter": {"disp_range": [8, -8]}}, [], "adapter.disp_range must be [dmin, dmax]"),
    ({"data": {"crop": [64]}}, [], "data.crop must be [h, w]"),
    ({"optim": {"betas": [0.9, 1.5]}}, [], "optim.betas"),
    ({"early_stop": {"criterion": "loss"}}, [], "early_stop.criterion must be one of"),
    ({"data": {"test": ["a", 3]}}, [], "data.test"),
])
def test_bad_values_are_one_line_errors_naming_the_key(user, overrides, needle):
    merged = json.loads(json.dumps(MINIMAL))
    for key, value in user.items():
        merged[key] = {**merged[key], **value} if isinstance(value, dict) and key in merged else value
    with pytest.raises(RsadaptError) as info:
        resolve_config(merged, overrides)
    message = str(info.value)
    assert needle in message and "\n" not in message


def test_required_keys():
    with pytest.raises(RsadaptError, match="model.arch is required"):
        resolve_config({"data": {"train": "x:y"}})
    with pytest.raises(RsadaptError, match="data.train is required"):
        resolve_config({"model": {"arch": "x"}})


def test_cli_reports_config_errors_on_one_line(tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**MINIMAL, "optim": {"lr": "fast"}}))
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == 'rsadapt: error: config: optim.lr must be float or null, got "fast"'
    assert not (tmp_path / "run").exists()
    path.write_text("{not json")
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run")]) == 2
    assert str(path) in capsys.readouterr().err


def test_cli_print_config(tmp_path, capsys):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(MINIMAL))
    assert main(["train", "--config", str(path), "--set", "seed=7", "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == resolve_config(MINIMAL, ["seed=7"])


def test_cli_help_config_lists_every_key_with_its_default(capsys):
    assert main(["train", "--help-config"]) == 0
    lines = capsys.readouterr().out.splitlines()
    keys = [key for key, *_ in describe()]
    assert [line.split()[0] for line in lines] == keys
    crop = next(line for line in lines if line.startswith("data.crop "))
    assert "[512, 512]" in crop and "list|null" in crop
