"""One meaning of --quiet and --json across the verbs, the synth progress bar, zoo names = folders,
help texts that say the truth (demo's default model, torchrun), and the user zoo for publish."""
from __future__ import annotations

import io
import json
import shutil

import pytest

from rsadapt import zoo
from rsadapt.cli.main import build_parser, main

PROGRESS_VERBS = ["demo", "synth", "stats", "train", "adapt", "eval", "predict", "study"]


def _help(*verbs: str) -> str:
    parser = build_parser()
    buf = io.StringIO()
    sub = next(a for a in parser._actions if a.dest == "verb")
    p = sub.choices[verbs[0]]
    for v in verbs[1:]:
        p = next(a for a in p._actions if getattr(a, "choices", None) and v in a.choices).choices[v]
    p.print_help(buf)
    return buf.getvalue()


@pytest.mark.parametrize("verb", PROGRESS_VERBS)
def test_every_verb_with_progress_takes_quiet(verb):
    assert "--quiet" in _help(verb)
    assert "--quiet" in _help("zoo", "publish")


def test_stats_no_progress_is_a_deprecated_alias_of_quiet(capsys):
    assert "deprecated alias of --quiet" in _help("stats")
    assert main(["stats", "synth:rural:1:0?size=32", "--no-progress", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["bands"] >= 1
    assert err.strip() == "rsadapt: warning: `stats --no-progress` is deprecated; use --quiet"
    assert main(["stats", "synth:rural:1:0?size=32", "--quiet", "--json"]) == 0
    assert capsys.readouterr().err == ""


TINY = ["--model", "hmsmnet_tiny", "--disp-range", "-8", "8", "--normalization", "image"]


def test_eval_json_prints_to_stdout_and_json_out_writes(tmp_path, capsys):
    spec = "synth:rural:1:0?size=32"
    assert main(["eval", *TINY, "--dataset", spec, "--json", "--quiet"]) == 0
    out, err = capsys.readouterr()
    result = json.loads(out)  # nothing but the JSON on stdout
    assert list(result["datasets"]) == [spec] and err == ""
    target = tmp_path / "r.json"
    assert main(["eval", *TINY, "--dataset", spec, "--json-out", str(target), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert out.startswith(f"== {spec}") and json.loads(target.read_text())["datasets"][spec]["n_images"] == 1
    old = tmp_path / "old.json"
    assert main(["eval", *TINY, "--dataset", spec, "--json", str(old), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert old.is_file() and out.startswith("== ")
    assert err.strip() == f"rsadapt: warning: `eval --json {old}` is deprecated; use --json-out {old}"
    assert main(["eval", *TINY, "--dataset", spec, "--json", str(old), "--json-out", str(target)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_synth_shows_a_progress_bar_on_a_terminal_unless_quiet(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert main(["synth", "--region", "rural", "--n", "2", "--size", "32", "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "synth" in err and "2/2" in err
    assert main(["synth", "--region", "rural", "--n", "2", "--size", "32", "--out", str(tmp_path / "b"), "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "wrote 2 pairs" in out


def test_zoo_list_names_models_by_their_folder(tmp_path, monkeypatch, capsys):
    builtin = zoo.builtin_zoo_dir()
    tag = next(t for t in zoo.list_tags() if zoo.resolve(t).parent == builtin)
    arch = tag.split(".")[0]
    shutil.copytree(builtin / tag, tmp_path / f"{arch}.renamed")
    monkeypatch.setenv(zoo.ZOO_PATH_ENV, str(tmp_path))
    assert main(["zoo", "list", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows[f"{arch}.renamed"]["card_name"] == tag and "card_name" not in rows[tag]
    assert main(["zoo", "list"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith(f"{arch}.renamed "))
    assert f"(card says {tag})" in line
    assert main(["zoo", "verify", f"{arch}.renamed", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["name"] == f"{arch}.renamed" and row["ok"] is True and len(row["sha256"]) == 64


def test_help_texts_name_the_real_default_model_and_torchrun():
    from rsadapt.demo import DEFAULT_MODEL

    assert f"(default: {DEFAULT_MODEL})" in " ".join(_help("demo").split())
    text = " ".join(_help("train").split())
    assert "torchrun --nproc_per_node=N -m rsadapt train" in text
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    assert "torchrun --standalone --nproc_per_node=2 -m rsadapt train" in doc


def test_the_user_zoo_is_the_first_zoo_path_entry_else_the_platform_data_dir(tmp_path, monkeypatch):
    import sys

    monkeypatch.delenv(zoo.ZOO_PATH_ENV, raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    if sys.platform.startswith("linux"):
        assert zoo.user_zoo_dir() == tmp_path / "xdg" / "rsadapt" / "zoo"
    assert zoo.user_zoo_dir() not in zoo.search_path()  # not there until something is published
    zoo.user_zoo_dir().mkdir(parents=True)
    assert zoo.search_path()[-1] == zoo.user_zoo_dir()
    monkeypatch.setenv(zoo.ZOO_PATH_ENV, f"{tmp_path / 'first'}{__import__('os').pathsep}{tmp_path / 'second'}")
    assert zoo.user_zoo_dir() == tmp_path / "first"
    import site

    assert not any(str(zoo.user_zoo_dir()).startswith(p) for p in site.getsitepackages())


def test_zoo_publish_defaults_to_the_user_zoo(tmp_path, monkeypatch, capsys):
    import rsadapt

    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image")
    rsadapt.save_pretrained(model, tmp_path / "run" / "final")
    monkeypatch.delenv(zoo.ZOO_PATH_ENV, raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert main(["zoo", "publish", str(tmp_path / "run" / "final"), "--tag", "mine", "--quiet"]) == 0
    target = zoo.user_zoo_dir() / "hmsmnet_tiny.mine"
    assert capsys.readouterr().out.strip() == str(target) and (target / "card.json").is_file()
    assert zoo.resolve("hmsmnet_tiny.mine") == target  # and it is found again by its tag
