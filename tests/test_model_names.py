"""Model names are parsed in one place (rsadapt.model_name) and resolved in one (rsadapt.resolver): every
entry point reads a name the same way (cheap: no inference, one small zoo model loaded)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.errors import RsadaptError
from rsadapt.model_name import local_dir, parse_model_name, split_model_name_tag
from rsadapt.resolver import check_device, parse, resolve_model


@pytest.mark.parametrize("name, kind, arch, tag, location, explicit", [
    ("local-dir:runs/x.y/final", "dir", "", "", "runs/x.y/final", True),
    ("local-dir:plain", "dir", "", "", "plain", True),
    ("runs/tiny/final", "dir", "", "", "runs/tiny/final", False),
    ("./m", "dir", "", "", "./m", False),
    (".", "dir", "", "", ".", False),
    ("hmsmnet_lite.synth", "tag", "hmsmnet_lite", "synth", "", False),
    ("arch.", "tag", "arch", "", "", False),
    ("hmsmnet_tiny", "arch", "hmsmnet_tiny", "", "", False),
])
def test_the_parser_reads_each_form(name, kind, arch, tag, location, explicit):
    parsed = parse_model_name(name)
    assert (parsed.kind, parsed.arch, parsed.tag, parsed.location, parsed.explicit) == (kind, arch, tag, location,
                                                                                          explicit)
    assert parsed.text == name


def test_split_and_local_dir(tmp_path):
    assert split_model_name_tag("a.b.c") == ("a", "b.c")
    assert split_model_name_tag("arch", no_tag="default") == ("arch", "default")
    parsed = parse_model_name(local_dir(tmp_path / "m"))
    assert parsed.explicit and parsed.path == tmp_path / "m"
    assert parse_model_name("local-dir:~/m").path == Path.home() / "m"


def test_a_bare_word_is_an_architecture_before_a_folder_of_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "hmsmnet_tiny").mkdir()  # e.g. a training run's folder named after the architecture
    (tmp_path / "mine").mkdir()
    assert parse("hmsmnet_tiny").kind == "arch"
    assert parse("mine").kind == "dir" and parse("mine").location == "mine"
    assert parse("nosuchword").kind == "arch"  # neither: the resolver says it is unknown
    assert parse_model_name("mine").kind == "arch"  # without the registry the zoo's own lookup decides


def test_every_entry_point_loads_a_bare_folder_name_the_same(tmp_path, monkeypatch):
    torch.manual_seed(0)
    saved = rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image")
    zoo.save_pretrained(saved, tmp_path / "mine", tag="mine")
    monkeypatch.chdir(tmp_path)
    for model in (rsadapt.create_model("mine", pretrained=True), resolve_model("mine"), zoo.load_model("mine"),
                  rsadapt.create_model("./mine", pretrained=True), resolve_model(local_dir(tmp_path / "mine"))):
        assert model.card.name == "hmsmnet_tiny.mine"
        assert all(torch.equal(v, saved.state_dict()[k]) for k, v in model.state_dict().items())


def test_names_that_are_no_model_are_one_line_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("not a model")
    with pytest.raises(RsadaptError, match="unknown model 'nope': not an architecture"):
        resolve_model("nope")
    with pytest.raises(RsadaptError, match="model directory not found: afile"):
        resolve_model("afile")
    with pytest.raises(RsadaptError, match=r"afile: not a model directory \(needs card.json"):
        rsadapt.create_model("afile", pretrained=True)
    with pytest.raises(RsadaptError, match=r"no card.json in this directory \(from 'local-dir:"):
        zoo.load_model(local_dir(tmp_path))
    with pytest.raises(RsadaptError, match="rsadapt.predict: 'hmsmnet_tiny' is an architecture without weights"):
        resolve_model("hmsmnet_tiny", api="rsadapt.predict")
    with pytest.raises(RsadaptError, match="rsadapt.predict: model must be a zoo tag.*got int 7"):
        resolve_model(7, api="rsadapt.predict")


def test_an_adapted_model_passes_the_api_untouched_and_the_cli_puts_it_in_eval_mode():
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image")
    assert model.training
    assert resolve_model(model, api="rsadapt.predict") is model and model.training
    assert resolve_model(model) is model and not model.training
    with pytest.raises(RsadaptError, match="bare network"):
        resolve_model(model.network, api="rsadapt.predict")


def test_the_device_is_checked_once_for_every_verb():
    assert check_device(None) is None and check_device("cpu") == torch.device("cpu")
    assert check_device("auto", allow_auto=True).type in ("cpu", "cuda")
    with pytest.raises(RsadaptError, match=r"--device 'auto' is not a device name"):
        check_device("auto")
    with pytest.raises(RsadaptError, match=r"^device 'tpu9' is not a device name"):
        check_device("tpu9", key="device", allow_auto=True)
    if not torch.cuda.is_available():
        with pytest.raises(RsadaptError, match=r"device cuda: no CUDA GPU .*\(use 'auto' or 'cpu'\)"):
            check_device("cuda", key="device", allow_auto=True)
        with pytest.raises(RsadaptError, match=r"--device cuda:1: no CUDA GPU .*\(use --device cpu\)"):
            check_device("cuda:1")
