"""`rsadapt demo --quick` end to end: the report's numbers are the evaluator's numbers, the kept model
is the lowest-CE one, and the panels and curves it links exist."""
import json
import re

import pytest

import rsadapt
from rsadapt import zoo
from rsadapt.cli.main import main
from rsadapt.demo import DEFAULT_MODEL, QUICK, target_spec
from rsadapt.evaluate import evaluate


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    if DEFAULT_MODEL not in zoo.list_tags():
        pytest.skip(f"zoo model {DEFAULT_MODEL} not present")
    out = tmp_path_factory.mktemp("demo") / "out"
    assert main(["demo", "--quick", "--quiet", "--out", str(out)]) == 0
    return out


def test_report_has_the_before_after_table_with_the_evaluators_numbers(demo_out):
    report = (demo_out / "report.md").read_text()
    summary = json.loads((demo_out / "summary.json").read_text())
    rows = {m.group(1): float(m.group(2)) for m in
            re.finditer(r"^\| (before adaptation|after unsupervised adaptation) \| ([0-9.]+) \|", report, re.M)}
    assert rows["before adaptation"] == pytest.approx(summary["before"]["epe"], abs=5e-4)
    assert rows["after unsupervised adaptation"] == pytest.approx(summary["after"]["epe"], abs=5e-4)
    # the "before" row is the zoo model on the held-out target set, recomputed independently here
    spec = target_spec(QUICK.n_test, 30_000, QUICK.size)
    fresh = evaluate(rsadapt.create_model(DEFAULT_MODEL, pretrained=True), [spec])
    assert summary["before"]["epe"] == pytest.approx(fresh["datasets"][spec]["epe"], rel=1e-5)
    for link in re.findall(r"\]\(([^)]+\.png)\)", report):
        assert (demo_out / link).is_file(), link


def test_kept_model_is_the_lowest_consistency_error(demo_out):
    summary = json.loads((demo_out / "summary.json").read_text())
    ces = [(h["ce"], h["step"]) for h in summary["history"] if h["ce"] is not None]
    assert len(ces) >= 2
    assert min(ces)[1] == summary["best_step"]
    assert summary["stop_reason"] in ("consistency_rise", "epochs")


def test_demo_refuses_to_overwrite_a_foreign_folder(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("keep me")
    assert main(["demo", "--quick", "--quiet", "--out", str(tmp_path)]) == 2
    assert "not a previous demo output" in capsys.readouterr().err
    assert (tmp_path / "mine.txt").read_text() == "keep me"
