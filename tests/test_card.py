import json

import pytest

from rsadapt.card import ModelCard, Normalization, Training, Weights
from rsadapt.errors import RsadaptError


def _card():
    return ModelCard(
        arch="hmsmnet_lite", tag="synth", disp_range=[-48, 32], in_chans=3,
        normalization=Normalization(mode="dataset", mean=[71.25, 80.5, 66.0], std=[30.5, 28.25, 27.0]),
        bit_depth=8, nodata=-999.0,
        training=Training(data=["synth:mixed:512:0"], manner="pretrain", recipe="zoo/recipes/hmsmnet_lite.json",
                          config={"epochs": 3, "optim": {"lr": 1e-4}}),
        metrics={"synth-val": {"epe": 0.731, "d1": 0.021}},
        weights=Weights(sha256="ab" * 32, size=123, dtype="float16"),
        source="trained by rsadapt",
    )


def test_json_round_trip_is_exact():
    card = _card()
    text = card.to_json()
    again = ModelCard.from_json(text)
    assert again == card
    assert again.to_json() == text
    assert again.name == "hmsmnet_lite.synth"
    assert json.loads(text)["normalization"]["mean"] == [71.25, 80.5, 66.0]


def test_save_and_load(tmp_path):
    card = _card()
    card.save(tmp_path / "card.json")
    assert ModelCard.load(tmp_path / "card.json") == card


@pytest.mark.parametrize("path,key", [((), "colour"), (("normalization",), "median"), (("training",), "optimiser")])
def test_unknown_key_is_an_error_naming_it(path, key):
    data = _card().to_dict()
    target = data
    for p in path:
        target = target[p]
    target[key] = 1
    with pytest.raises(RsadaptError, match=repr(key)):
        ModelCard.from_dict(data)


def test_invalid_values_are_rejected():
    data = _card().to_dict()
    data["disp_range"] = [10, -10]
    with pytest.raises(RsadaptError, match="disp_range"):
        ModelCard.from_dict(data)
    data = _card().to_dict()
    data["training"]["manner"] = "semi"
    with pytest.raises(RsadaptError, match="semi"):
        ModelCard.from_dict(data)
    with pytest.raises(RsadaptError, match="missing key 'arch'"):
        ModelCard.from_dict({"tag": "x"})


def test_unreadable_card_names_the_file(tmp_path):
    with pytest.raises(RsadaptError, match="nope.json"):
        ModelCard.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(RsadaptError, match="bad.json: invalid JSON"):
        ModelCard.load(bad)
