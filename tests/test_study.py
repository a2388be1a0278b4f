"""``rsadapt study``: tables with best / second best / in-domain marks from injected eval results, domains
from dataset meta, config errors, and one tiny end-to-end study (two 1-step trainings, reused on rerun)."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.study import parse_study, run_study, study_domains

TRAIN_A, TRAIN_B = "synth:us-suburban:2:0?size=128", "synth:cn-dense:2:0?size=128"


def _config():
    train = {"adapter": {"disp_range": [-16, 16], "normalization": "image"}}
    return {"title": "t", "models": [{"grid": {"arch": ["netx"], "train_set": [TRAIN_A, TRAIN_B],
                                               "manner": ["supervised", "unsupervised"]}, "train": train}],
            "test_sets": [{"name": "A", "spec": "synth:us-suburban:1:9?size=64"},
                          {"name": "B", "spec": "synth:cn-dense:1:9?size=64"}]}


def _parse_markdown(text: str, table: int = 0, header: bool = False) -> list[list[str]]:
    """Body rows (with ``header``, the header row first) of the ``table``-th Markdown table (0: the main
    one, 1: predicted vs actual, 2: CE per test set)."""
    blocks, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            current.append(line)
        elif current:
            blocks.append(current)
            current = []
    rows = [line for line in blocks[table] if not line.startswith("|---")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in (rows if header else rows[1:])]


def test_tables_mark_best_second_and_in_domain_from_injected_results(tmp_path):
    cfg = parse_study(_config())
    names = [m.name for m in cfg.models]
    assert len(names) == 4 and [m.manner for m in cfg.models] == ["supervised", "unsupervised"] * 2
    rng = np.random.default_rng(3)
    results = {(n, t): {"epe": float(rng.uniform(0.5, 3)), "d1": float(rng.uniform(0.01, 0.3))}
               for n in names for t in ("A", "B")}
    in_domain = {(n, t): (m.train_set == TRAIN_A) == (t == "A") for m, n in zip(cfg.models, names) for t in ("A", "B")}
    # the in-domain cells are the best numbers of their columns: they must still not be ranked
    for key, inside in in_domain.items():
        if inside:
            results[key] = {"epe": 0.01, "d1": 0.0001}
    summary = run_study(cfg, tmp_path, results=results, in_domain=in_domain)

    table = _parse_markdown((tmp_path / "study.md").read_text())
    assert [(r[0], r[1], r[2]) for r in table] == [(m.arch, f"`{m.train_set}`", m.manner) for m in cfg.models]
    for ti, test in enumerate(("A", "B")):
        for mi, metric in enumerate(("epe", "d1")):
            column = [r[3 + 2 * ti + mi] for r in table]
            cross = sorted((results[(n, test)][metric], n) for n in names if not in_domain[(n, test)])
            for n, cell in zip(names, column):
                value = results[(n, test)][metric]
                text = f"{100 * value:.2f}" if metric == "d1" else f"{value:.3f}"
                if in_domain[(n, test)]:
                    assert cell == f"*{text}*†"
                elif n == cross[0][1]:
                    assert cell == f"**{text}**"
                elif n == cross[1][1]:
                    assert cell == f"<u>{text}</u>"
                else:
                    assert cell == text
    with open(tmp_path / "study.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert float(rows[0]["A EPE"]) == results[(names[0], "A")]["epe"]
    best_b = min((results[(n, "B")]["epe"], n) for n in names if not in_domain[(n, "B")])[1]
    assert "epe:best" in next(r for r in rows if r["model"] == best_b)["B marks"]
    assert all(r["A marks"] == "in-domain" for r, m in zip(rows, cfg.models) if m.train_set == TRAIN_A)
    # scatter: 2 (arch, train set) pairs × 2 test sets; in-domain points flagged
    points = summary["scatter"]
    assert len(points) == 4 and sum(p["in_domain"] for p in points) == 2
    for p in points:
        sup = next(n for m, n in zip(cfg.models, names) if m.train_set == p["train_set"] and m.manner == "supervised")
        assert p["supervised"] == results[(sup, p["test"])]["epe"]
    import cv2

    image = cv2.imread(str(tmp_path / "study_scatter.png"))
    assert image is not None and image.shape[0] > 200 and image.std() > 5


def test_domains_come_from_dataset_meta_city_and_sensor():
    cfg = parse_study(_config())
    domains = study_domains(cfg)
    for m in cfg.models:
        assert domains[(m.name, "A")] == (m.train_set == TRAIN_A)
        assert domains[(m.name, "B")] == (m.train_set == TRAIN_B)
    # an explicit domains entry overrides the meta (same city, other sensor → not in-domain)
    data = _config()
    data["domains"] = {"A": {"city": "us-suburban", "sensor": "GaoFen-7"}}
    domains = study_domains(parse_study(data))
    assert not any(domains[(m.name, "A")] for m in parse_study(data).models)


@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d.update(model_list=[]), "'model_list'"),
    (lambda d: d["models"][0]["grid"].update(manner=[]), "grid.manner"),
    (lambda d: d.update(test_sets=[]), "test_sets"),
    (lambda d: d.update(eval={"d1": "d2"}), "'d2'"),
    (lambda d: d["models"].append({"model": "x.y", "train": {}}), "exactly one"),
    (lambda d: d.update(predict="yes"), "predict must be"),
    (lambda d: d.update(predict={"max_pairs": 0}), "predict.max_pairs"),
    (lambda d: d.update(predict={"distanse": True}), "'distanse'"),
])
def test_config_errors_are_one_line_naming_the_key(mutate, needle, tmp_path, capsys):
    data = _config()
    mutate(data)
    with pytest.raises(RsadaptError, match=needle.replace("[", r"\[").replace(".", r"\.")):
        parse_study(data)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(data))
    assert main(["study", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rsadapt: error:")


def test_tiny_end_to_end_study_trains_evaluates_and_reuses_runs(tmp_path, capsys):
    train = {"adapter": {"disp_range": [-16, 16], "normalization": "image"},
             "data": {"crop": [128, 128], "val_max_samples": 1}, "epochs": 1, "max_steps": 1,
             "optim": {"preset": "scratch"}, "device": "cpu", "log": {"quiet": True, "curves": False}}
    study = {"title": "tiny", "models": [{"grid": {"arch": ["hmsmnet_tiny"], "train_set": [TRAIN_A],
                                                   "manner": ["supervised", "unsupervised"]}, "train": train}],
             "test_sets": [{"name": "A", "spec": "synth:us-suburban:1:7?size=128"},
                           {"name": "B", "spec": "synth:cn-dense+wv3:1:7?size=128"}],
             "eval": {"max_samples": 1}}
    path = tmp_path / "study.json"
    path.write_text(json.dumps(study))
    assert main(["study", "--config", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    out = tmp_path / "out"
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert len(runs) == 2 and all((out / "runs" / r / "final" / "card.json").is_file() for r in runs)
    summary = json.loads((out / "study.json").read_text())
    cells = {(c["model"], c["test"], c["metric"]): c for c in summary["cells"]}
    assert all(c["in_domain"] == (t == "A") for (_, t, _), c in cells.items())
    assert all(c["value"] is not None and math.isfinite(c["value"]) for c in cells.values())
    # the numbers are the evaluation of the trained final model
    from rsadapt.evaluate import evaluate

    sup = next(m for m in summary["models"] if m["manner"] == "supervised")
    again = evaluate(sup["model"] if sup["model"] else "", ["synth:cn-dense+wv3:1:7?size=128"], max_samples=1)
    assert cells[(sup["name"], "B", "epe")]["value"] == pytest.approx(
        again["datasets"]["synth:cn-dense+wv3:1:7?size=128"]["epe"], rel=1e-5)
    assert "*" in (out / "study.md").read_text() and (out / "study_scatter.png").is_file()
    # predicted vs actual: every row has the model's CE on each test set (computed, not injected)
    assert len(summary["predicted"]) == 4 and all(math.isfinite(r["ce"]) and r["ce"] >= 0 for r in summary["predicted"])
    assert all(r["distance"] is not None for r in summary["predicted"])

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run must be reused, not retrained")

    summary2 = run_study(path, out, train_fn=no_training)
    assert [c["value"] for c in summary2["cells"]] == [c["value"] for c in summary["cells"]]
    # a CE cache made with other settings is recomputed (the evaluations stay cached: the model is then
    # loaded for the CE alone — this used to reach model_scores(None) and fail)
    study["predict"] = {"max_pairs": 2}
    path.write_text(json.dumps(study))
    summary3 = run_study(path, out, train_fn=no_training)
    assert [c["value"] for c in summary3["cells"]] == [c["value"] for c in summary["cells"]]
    assert all(math.isfinite(r["ce"]) for r in summary3["predicted"])
    ce_files = sorted(out.rglob("*.ce.json"))
    assert ce_files and all(json.loads(f.read_text())["max_pairs"] == 2 for f in ce_files)


def test_zoo_model_rows_take_their_training_domain_from_the_card(tmp_path):
    import rsadapt
    from rsadapt.card import Training

    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                          normalization="image")
    rsadapt.save_pretrained(model, tmp_path / "m", training=Training(data=["synth:us-suburban+wv3:4:0?size=48"],
                                                                     manner="supervised"))
    cfg = parse_study({"models": [{"model": f"local-dir:{tmp_path / 'm'}", "name": "zoo-row"}],
                       "test_sets": ["synth:us-suburban+wv3:2:99?size=48", "synth:rural+wv3:2:99?size=48"]})
    assert cfg.models[0].manner == "supervised"
    marks = study_domains(cfg)
    names = [t.name for t in cfg.test_sets]
    assert marks[("zoo-row", names[0])] is True and marks[("zoo-row", names[1])] is False


def test_predicted_columns_rank_the_in_domain_training_set_first_and_agree_with_injected_epe(tmp_path):
    sets = {"sub": "synth:us-suburban+wv3:4:0?size=96", "dense": "synth:cn-dense+wv3:4:0?size=96",
            "rur": "synth:rural+wv3:4:0?size=96"}
    models = [{"model": f"m-{k}.x", "name": f"m-{k}", "train_set": spec, "manner": "supervised"}
              for k, spec in sets.items()]
    cfg = parse_study({"models": models, "test_sets": [{"name": "T", "spec": "synth:cn-dense+wv3:4:77?size=96"}],
                       "predict": {"max_pairs": 4}})
    # injected numbers: EPE best for the in-domain model; CE ordered as EPE except one swap
    epe = {"m-dense": 1.0, "m-sub": 3.0, "m-rur": 2.0}
    ce = {"m-dense": 0.5, "m-sub": 1.0, "m-rur": 1.5}
    results = {(n, "T"): {"epe": epe[n], "d1": 0.1, "ce": ce[n]} for n in epe}
    summary = run_study(cfg, tmp_path, results=results, in_domain={})
    rows = {r["model"]: r for r in summary["predicted"]}
    assert rows["m-dense"]["distance_rank"] == 1 and rows["m-dense"]["epe_rank"] == 1
    assert rows["m-dense"]["distance"] < min(rows["m-sub"]["distance"], rows["m-rur"]["distance"])
    assert [rows[n]["ce_rank"] for n in ("m-dense", "m-sub", "m-rur")] == [1, 2, 3]
    agreement = summary["agreement"]["T"]
    assert agreement["ce"]["spearman"] == pytest.approx(0.5) and agreement["ce"]["pairwise_agreement"] == pytest.approx(2 / 3)
    from rsadapt.recommend import spearman

    names = list(epe)
    assert agreement["distance"]["spearman"] == pytest.approx(
        spearman([rows[n]["distance"] for n in names], [epe[n] for n in names]))
    table = _parse_markdown((tmp_path / "study.md").read_text(), table=1)
    assert [r[0] for r in table] == ["m-sub", "m-dense", "m-rur"]
    dense = table[1]
    assert dense[1].endswith("(1)") and dense[2] == "0.500 (1)" and dense[3] == "1"
    with open(tmp_path / "study.csv", newline="") as fh:
        csv_rows = {r["model"]: r for r in csv.DictReader(fh)}
    assert float(csv_rows["m-rur"]["T ce"]) == 1.5 and csv_rows["m-rur"]["T epe_rank"] == "2"
    # switched off: no second table, no columns
    cfg_off = parse_study({"models": models, "test_sets": ["synth:cn-dense+wv3:4:77?size=96"], "predict": False})
    run_study(cfg_off, tmp_path / "off", results={}, in_domain={})
    assert "Predicted vs actual" not in (tmp_path / "off" / "study.md").read_text()
