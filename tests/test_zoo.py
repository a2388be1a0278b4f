"""The zoo: save_pretrained → load_model round trips, search path, hash verification, CLI."""
from __future__ import annotations

import json

import pytest
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.adapter import Stats, adapt
from rsadapt.card import ModelCard
from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError

ARCH = "hmsmnet_tiny"


@pytest.fixture(scope="module")
def adapted():
    assert ARCH in rsadapt.list_models(), f"{ARCH} not registered"
    torch.manual_seed(0)
    stats = Stats(bands=3, mean=[120.0, 118.0, 110.0], std=[45.0, 42.0, 40.0], count=[10, 10, 10], bit_depth=8)
    model = adapt(rsadapt.create_model(ARCH, disp_range=(-16, 16)), stats=stats).eval()
    # non-trivial BN statistics so a lost buffer would change the outputs
    with torch.no_grad():
        for m in model.network.modules():
            if isinstance(m, torch.nn.BatchNorm2d) or isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.8, 1.2)
    return model


def _pair(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, 32, 48, generator=gen) * 255, torch.rand(1, 3, 32, 48, generator=gen) * 255


def test_save_then_load_local_dir_rebuilds_identical_model(adapted, tmp_path):
    out = tmp_path / f"{ARCH}.unit"
    rsadapt.save_pretrained(adapted, out, tag="unit", metrics={"us3d": {"epe": 1.5}})
    card = ModelCard.load(out / "card.json")
    assert card.name == f"{ARCH}.unit" and card.normalization.mean == [120.0, 118.0, 110.0]
    assert card.weights.size == (out / "model.safetensors").stat().st_size and len(card.weights.sha256) == 64
    loaded = rsadapt.create_model(f"local-dir:{out}", pretrained=True).eval()
    left, right = _pair()
    with torch.no_grad():
        assert torch.equal(adapted(left, right).disparity, loaded(left, right).disparity)
    assert loaded.card.metrics == {"us3d": {"epe": 1.5}} and loaded.disp_range == (-16, 16)
    assert not list(out.glob(".*tmp"))  # atomic writes leave no temp file


def test_tag_resolves_through_zoo_path_env(adapted, tmp_path, monkeypatch):
    rsadapt.save_pretrained(adapted, tmp_path / f"{ARCH}.envtag", tag="envtag")
    monkeypatch.setenv(zoo.ZOO_PATH_ENV, str(tmp_path))
    assert f"{ARCH}.envtag" in zoo.list_tags()
    assert f"{ARCH}.envtag" in rsadapt.list_models(pretrained=True) and rsadapt.is_model(f"{ARCH}.envtag")
    assert zoo.resolve(f"{ARCH}.envtag") == tmp_path / f"{ARCH}.envtag"
    model = rsadapt.create_model(f"{ARCH}.envtag", pretrained=True)
    assert model.card.tag == "envtag"
    with pytest.raises(RsadaptError, match=f"available for {ARCH}: {ARCH}.envtag"):
        zoo.resolve(f"{ARCH}.nosuch")


def test_float16_storage_loads_back_as_float32(adapted, tmp_path):
    out = rsadapt.save_pretrained(adapted, tmp_path / "half", dtype="float16")
    full = rsadapt.save_pretrained(adapted, tmp_path / "full")
    assert (out / "model.safetensors").stat().st_size < 0.6 * (full / "model.safetensors").stat().st_size
    loaded = zoo.load_model(out).eval()
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    left, right = _pair(1)
    with torch.no_grad():
        diff = (adapted(left, right).disparity - loaded(left, right).disparity).abs()
    # half-precision rounding grows through the ten random residual blocks: small on average, never a
    # lost buffer's whole pixels
    assert diff.mean() < 0.1 and diff.max() < 1.0, (float(diff.mean()), float(diff.max()))
    bn = next(m for m in loaded.network.modules() if isinstance(m, torch.nn.BatchNorm2d))
    bn.reset_running_stats()  # what a lost buffer would do: far larger than the rounding
    with torch.no_grad():
        lost = (adapted(left, right).disparity - loaded(left, right).disparity).abs()
    assert lost.mean() > 5 * diff.mean()


def test_tampered_weights_refused_before_loading(adapted, tmp_path):
    out = rsadapt.save_pretrained(adapted, tmp_path / "tampered")
    blob = bytearray((out / "model.safetensors").read_bytes())
    blob[-5] ^= 0xFF
    (out / "model.safetensors").write_bytes(bytes(blob))
    with pytest.raises(RsadaptError, match="sha256 .* does not match") as info:
        rsadapt.create_model(f"local-dir:{out}", pretrained=True)
    assert "\n" not in str(info.value)
    assert main(["zoo", "verify", f"local-dir:{out}"]) == 2


def test_strict_load_names_the_mismatched_key(adapted, tmp_path):
    from safetensors.torch import load_file, save_file

    out = rsadapt.save_pretrained(adapted, tmp_path / "strict")
    state = load_file(out / "model.safetensors")
    dropped = sorted(state)[0]
    del state[dropped]
    save_file(state, out / "model.safetensors")
    card = json.loads((out / "card.json").read_text())
    from rsadapt.utils import sha256_file

    card["weights"].update(sha256=sha256_file(out / "model.safetensors"), size=(out / "model.safetensors").stat().st_size)
    (out / "card.json").write_text(json.dumps(card))
    with pytest.raises(RsadaptError, match=f"1 missing \\(first: {dropped}\\)"):
        zoo.load_model(out)


def test_zoo_cli_list_info_verify(adapted, tmp_path, monkeypatch, capsys):
    rsadapt.save_pretrained(adapted, tmp_path / f"{ARCH}.cli", tag="cli")
    monkeypatch.setenv(zoo.ZOO_PATH_ENV, str(tmp_path))
    assert main(["zoo", "list", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows[f"{ARCH}.cli"]["disp_range"] == [-16, 16] and rows[f"{ARCH}.cli"]["normalization"] == "dataset"
    assert main(["zoo", "info", f"{ARCH}.cli"]) == 0
    assert json.loads(capsys.readouterr().out)["arch"] == ARCH
    assert main(["zoo", "verify", f"{ARCH}.cli"]) == 0
    assert "ok" in capsys.readouterr().out


def test_builtin_zoo_cards_validate_and_hashes_match():
    tags = [t for t in zoo.list_tags() if zoo.resolve(t).parent == zoo.builtin_zoo_dir()]
    if not tags:
        pytest.skip("no model in the installation's zoo/ yet")
    for tag in tags:
        card = zoo.verify_dir(zoo.resolve(tag))
        assert card.name == tag
