"""docs/cli.md stays true to the CLI: every verb is documented with an example, every example command
parses with the real argument parser, and every config and dataset spec it shows is valid (cheap: no
training, no inference)."""
import json
import re
import shlex
from pathlib import Path

import pytest

import rsadapt
from rsadapt.cli.main import VERB_MODULES, build_parser

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
TEXT = DOC.read_text()
BLOCKS = re.findall(r"```(json|sh)\n(.*?)```", TEXT, re.S)


def _commands() -> list[list[str]]:
    """Each ``rsadapt …`` invocation of the sh blocks, as argv (env prefixes and ``&&`` chains split off)."""
    out = []
    for kind, body in BLOCKS:
        if kind != "sh":
            continue
        for line in body.splitlines():
            for part in line.split("&&"):
                words = shlex.split(part)
                while words and re.fullmatch(r"[A-Z_]+=.*", words[0]):
                    words = words[1:]
                if words and words[0] == "rsadapt":
                    out.append(words[1:])
    return out


COMMANDS = _commands()
CONFIGS = [json.loads(body) for kind, body in BLOCKS if kind == "json"]


@pytest.mark.parametrize("verb", VERB_MODULES)
def test_every_verb_has_a_section_and_an_example(verb):
    headings = [h for h in re.findall(r"^## (.+)$", TEXT, re.M)]
    assert any(f"`{verb}`" in h for h in headings), f"docs/cli.md has no section for `{verb}`"
    assert any(argv and argv[0] == verb for argv in COMMANDS), f"docs/cli.md has no `rsadapt {verb}` example"


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(a)[:60] for a in COMMANDS])
def test_example_command_parses(argv, capsys):
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help-config and friends are options, not exits; a parse error exits 2
        pytest.fail(f"`rsadapt {' '.join(argv)}` does not parse (exit {exc.code}): {capsys.readouterr().err.strip()}")
    assert getattr(args, "func", None) is not None, f"`rsadapt {' '.join(argv)}` names no verb"


def _specs_in_commands() -> list[str]:
    specs = []
    parser = build_parser()
    for argv in COMMANDS:
        args = parser.parse_args(argv)
        datasets = getattr(args, "dataset", None) or []
        datasets = [datasets] if isinstance(datasets, str) else datasets  # `adapt --dataset` takes one
        for value in [getattr(args, "spec", None), getattr(args, "batch", None), *datasets]:
            if isinstance(value, str) and ":" in value:
                specs.append(value)
    return specs


def _specs_in_configs() -> list[str]:
    specs = []
    for cfg in CONFIGS:
        data = cfg.get("data", {})
        specs += [data.get("train"), data.get("val"), *data.get("test", [])]
        specs += [t["spec"] if isinstance(t, dict) else t for t in cfg.get("test_sets", [])]
        for model in cfg.get("models", []):
            specs += model.get("grid", {}).get("train_set", [])
    return [s for s in specs if s]


@pytest.mark.parametrize("spec", sorted(set(_specs_in_commands() + _specs_in_configs())))
def test_example_dataset_specs_open(spec):
    location = spec.partition(":")[2]
    if location.startswith("/tmp/"):
        pytest.skip(f"{spec}: written by an earlier example (rsadapt synth)")
    if location.startswith("../shared"):
        if not SHARED.is_dir():
            pytest.skip("../shared (the shared US3D tiles) is not present")
        spec = spec.replace("../shared", str(SHARED), 1)
    dataset = rsadapt.load_dataset(spec)
    assert len(dataset) > 0
    if spec.startswith("synth:"):  # generated on demand: the count in the spec is the dataset's length
        assert len(dataset) == int(spec.split(":")[2])


def test_example_configs_validate():
    from rsadapt.study.config import parse_study
    from rsadapt.train import resolve_config

    trains = [c for c in CONFIGS if "models" not in c]
    studies = [c for c in CONFIGS if "models" in c]
    assert len(trains) == 2 and len(studies) == 1
    for cfg in trains:
        resolved = resolve_config(cfg)
        assert resolved["manner"] == cfg["manner"] and resolved["epochs"] == cfg["epochs"]
    unsup = next(c for c in trains if c["manner"] == "unsupervised")
    assert resolve_config(unsup)["early_stop"]["criterion"] == "consistency"
    assert "gt=0" in unsup["data"]["train"]  # the docs promise no ground truth is read
    study = parse_study(studies[0])
    assert [t.name for t in study.test_sets] == ["suburban", "JAX"] and len(study.models) == 2


def test_documented_conventions_match_the_code(capsys):
    from rsadapt.card import DISPARITY_CONVENTION
    from rsadapt.cli.main import main

    assert "x − d" in TEXT and "x + d_r" in TEXT and DISPARITY_CONVENTION.startswith("left pixel x is at x - d")
    # "one line, `rsadapt: error: …`, … exit status 2"
    assert "`rsadapt: error: …`" in TEXT
    capsys.readouterr()
    assert main(["inspect", "nosuchkind:somewhere"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rsadapt: error:") and err.count("\n") == 1 and "nosuchkind" in err
    # every `--flag` the prose mentions for a verb exists on that verb's parser
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "verb").choices
    for section in re.split(r"^## ", TEXT, flags=re.M)[1:]:
        verbs = [v for v in re.findall(r"`(\w+)`", section.splitlines()[0]) if v in sub]
        if len(verbs) != 1 or verbs[0] == "zoo":
            continue
        known = {s for a in sub[verbs[0]]._actions for s in a.option_strings}
        prose = "\n".join(l for l in section.split("```")[0::2])  # outside code blocks
        for flag in set(re.findall(r"`(--[a-z][a-z-]*)", prose)):
            assert flag in known, f"docs/cli.md `{verbs[0]}` mentions {flag}, which `rsadapt {verbs[0]}` lacks"


def _load_zoo_table_script():
    import importlib.util

    path = DOC.parent / "make_zoo_table.py"
    spec = importlib.util.spec_from_file_location("make_zoo_table", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_zoo_table_reads_every_card_metric_and_refuses_tampered_weights(tmp_path, monkeypatch):
    from rsadapt.zoo import save_pretrained

    make = _load_zoo_table_script()
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    metrics = {"selected_step": 40, "val": {"epe": 1.25, "d1": 0.0625, "d1_abs3": 0.075, "ce": 0.5},
               "test": {"synth:rural+wv3:2:5?size=64": {"epe": 2.5, "d1": 0.125, "d1_abs3": 0.25, "bad1": 0.5},
                        "us3d:../shared/data/us3d-jax": {"epe": 3.75, "d1": 0.3, "d1_abs3": 0.375}}}
    training = {"data": ["synth:mixed:8:0?size=64"], "manner": "supervised", "epochs": 2, "steps": 40,
                "config": {"seed": 7}}
    save_pretrained(model, tmp_path / "hmsmnet_tiny.good", tag="good", metrics=metrics, training=training)
    save_pretrained(model, tmp_path / "hmsmnet_tiny.bad", tag="bad", metrics=metrics, training=training)
    weights = tmp_path / "hmsmnet_tiny.bad" / "model.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 0xFF  # same size, different sha256
    weights.write_bytes(bytes(blob))
    (tmp_path / "junk.broken").mkdir()
    (tmp_path / "junk.broken" / "card.json").write_text('{"arch": "hmsmnet_tiny", "disp_range": [5, 1]}')
    monkeypatch.setenv("RSADAPT_ZOO_PATH", str(tmp_path))
    monkeypatch.setattr("rsadapt.zoo.builtin_zoo_dir", lambda: tmp_path / "no-builtin-zoo")  # only these cards

    text = make.render()
    # tags are sorted: bad, good, broken
    bad = text[text.index("## `hmsmnet_tiny.bad`"):text.index("## `hmsmnet_tiny.good`")]
    good = text[text.index("## `hmsmnet_tiny.good`"):text.index("## `junk.broken`")]
    n_params = sum(p.numel() for p in model.network.parameters())
    assert f"{n_params / 1e3:.1f} k" in good and "[-16, 16) px" in good and "seed 7" in good
    assert "| validation set | 1.250 | 6.25 | 7.50 | – | – | 0.500 |" in good
    assert "| test: `synth:rural+wv3:2:5?size=64` | 2.500 | 12.50 | 25.00 | 50.00 | – | – |" in good
    assert "| test: `us3d:../shared/data/us3d-jax` | 3.750 | 30.00 | 37.50 |" in good
    sha = (tmp_path / "hmsmnet_tiny.good" / "card.json").read_text().split('"sha256": "')[1][:16]
    assert f"sha256 `{sha}…` (verified)" in good
    assert "**Not usable:** weights refused" in bad and "does not match" in bad and "MISMATCH" in bad
    assert "**Not usable:** card does not validate" in text and "disp_range" in text.split("## `junk.broken`")[1]
    summary = text.split("## `")[0]
    assert summary.count("\n| `") == 3 and "**refused**" in summary

    out = tmp_path / "zoo.md"
    assert make.main(["--out", str(out)]) == 0 and out.read_text() == text
    assert make.main(["--out", str(out), "--check"]) == 0
    out.write_text(text + "stale\n")
    assert make.main(["--out", str(out), "--check"]) == 1


def test_zoo_table_without_cards_says_so(tmp_path, monkeypatch):
    make = _load_zoo_table_script()
    monkeypatch.setattr("rsadapt.zoo.builtin_zoo_dir", lambda: tmp_path / "nothing")
    monkeypatch.delenv("RSADAPT_ZOO_PATH", raising=False)
    text = make.render()
    assert "**No zoo models yet**" in text and "rsadapt train --config zoo/recipes/<tag>.json" in text
    assert "| model |" not in text
