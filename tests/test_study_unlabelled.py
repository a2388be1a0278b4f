"""``rsadapt study`` with test sets without ground truth: no evaluation there, CE only (equal to the CE the
recommender computes directly), "—" in the EPE / D1 cells, a CE table ranking the models on every set,
``"labels": true`` on such a set a one-line error before anything runs; and the domains config."""
from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.study import Cell, Row, build_table, parse_study, run_study, scatter_points
from rsadapt.study.config import dataset_has_labels
from test_study import _parse_markdown  # the Markdown table reader of the study tests

ROOT = Path(__file__).resolve().parents[1]
LABELLED = "synth:us-suburban:1:7?size=64"
GF7_LIKE = "synth:us-suburban+gf7:1:7?size=64&gt=0"  # 1-band uint16 pairs, ground truth dropped


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Two random tiny models (saved dirs), a list file of two pairs without a disparity column."""
    import rsadapt
    from rsadapt.api import load_dataset
    from rsadapt.io import write_tiff

    root = tmp_path_factory.mktemp("unlabelled")
    dirs = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                              normalization="image")
        rsadapt.save_pretrained(model, root / f"rand{seed}")
        dirs.append(f"local-dir:{root / f'rand{seed}'}")
    lines = []
    for i in range(2):
        s = load_dataset("synth:cn-dense+wv3:2:5?size=64")[i]
        for view in ("left", "right"):
            write_tiff(root / f"{view}{i}.tif", s[view].numpy().transpose(1, 2, 0).astype(np.uint8))
        lines.append(f"left{i}.tif right{i}.tif")
    (root / "pairs.txt").write_text("\n".join(lines) + "\n")
    study = {"title": "unlabelled", "eval": {"max_samples": 1}, "predict": {"ce": True, "distance": False, "max_pairs": 2},
             "models": [{"model": "hmsmnet_lite.synth", "name": "lite"},
                        {"model": dirs[0], "name": "rand1"}, {"model": dirs[1], "name": "rand2"}],
             "test_sets": [{"name": "L", "spec": LABELLED},
                           {"name": "U", "spec": f"list:{root / 'pairs.txt'}"},  # labels decided from the dataset
                           {"name": "G", "spec": GF7_LIKE, "labels": False}]}
    return root, study


def test_unlabelled_sets_get_ce_only_and_a_ranked_ce_table(setup, tmp_path):
    from rsadapt.api import load_dataset
    from rsadapt.evaluate import evaluate
    from rsadapt.losses import dataset_consistency_error
    from rsadapt.recommend import model_scores
    from rsadapt.resolver import resolve_model

    root, study = setup
    assert dataset_has_labels(LABELLED) and not dataset_has_labels(study["test_sets"][1]["spec"])
    assert not dataset_has_labels(GF7_LIKE)
    summary = run_study(study, tmp_path)
    assert summary["labels"] == {"L": True, "U": False, "G": False}
    cells = {(c["model"], c["test"], c["metric"]): c for c in summary["cells"]}
    names = ["lite", "rand1", "rand2"]
    assert {(t, k) for (_, t, k) in cells} == {("L", "epe"), ("L", "d1"), ("L", "ce"), ("U", "ce"), ("G", "ce")}
    ce = {(n, t): cells[(n, t, "ce")]["value"] for n in names for t in "LUG"}
    assert all(math.isfinite(v) and v > 0 for v in ce.values()), ce
    # no evaluation of an unlabelled set: only the CE caches exist for them
    evals = {p.name for p in (tmp_path / "evals").rglob("*.json")}
    assert "L.json" in evals and "U.json" not in evals and "G.json" not in evals
    # the labelled set's EPE is rsadapt.evaluate's for the same model and set
    spec_of = {m["name"]: m["model"] for m in study["models"]}
    for n in names:
        again = evaluate(spec_of[n], [LABELLED], max_samples=1)["datasets"][LABELLED]
        assert cells[(n, "L", "epe")]["value"] == pytest.approx(again["epe"], rel=1e-6)
        assert cells[(n, "L", "d1")]["value"] == pytest.approx(again["d1"], rel=1e-6)
    # the CE is the recommender's model_scores on the test set (ground truth dropped, whole images, max_pairs);
    # the 1-band 16-bit set through the refitted input convs; on a one-pair set it is also the pixel-weighted CE
    for n in names:
        model = resolve_model(spec_of[n])
        for t, spec in (("L", LABELLED), ("U", study["test_sets"][1]["spec"])):
            direct = model_scores(model, load_dataset(spec, gt=False), max_pairs=2, crop=None)["ce"]
            assert ce[(n, t)] == pytest.approx(direct, rel=1e-6)
        assert ce[(n, "L")] == pytest.approx(dataset_consistency_error(model, load_dataset(LABELLED, gt=False)),
                                             rel=1e-5)
        one_band = resolve_model(spec_of[n], in_chans=1, bit_depth=16)
        direct = model_scores(one_band, load_dataset(GF7_LIKE), max_pairs=2, crop=None)["ce"]
        assert ce[(n, "G")] == pytest.approx(direct, rel=1e-6)
    text = (tmp_path / "study.md").read_text()
    # main table: EPE / D1 of L are numbers, those of U and G are "—" (in-domain or not: never marked)
    main_rows = _parse_markdown(text, 0, header=True)
    assert main_rows[0][3:] == ["L EPE (px)", "L D1 (%)", "U EPE (px)", "U D1 (%)", "G EPE (px)", "G D1 (%)"]
    for row, n in zip(main_rows[1:], names):
        assert row[0] == n and row[3].strip("*<u>/†") == f"{cells[(n, 'L', 'epe')]['value']:.3f}"
        assert row[5:] == ["—"] * 4
    # the CE table: one row per model, a column per set, CE (rank among the models in CE order)
    ce_rows = _parse_markdown(text, 2, header=True)
    assert ce_rows[0] == ["Model", "L CE px (rank)", "U CE px (rank)", "G CE px (rank)"]
    for ti, t in enumerate("LUG"):
        order = sorted(names, key=lambda n: ce[(n, t)])
        for row, n in zip(ce_rows[1:], names):
            assert row[0] == n and row[1 + ti] == f"{ce[(n, t)]:.3f} ({order.index(n) + 1})"
            assert cells[(n, t, "ce")]["rank"] == order.index(n) + 1
    assert "Without ground truth (CE only; their EPE / D1 cells above are —): U, G." in text
    # predicted vs actual: the unlabelled sets are not compared with an EPE they do not have
    assert set(summary["agreement"]) == {"L"} and "- U: no ground truth" in text and "- G: no ground truth" in text
    with open(tmp_path / "study.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert all(r["U EPE"] == "" and r["U D1"] == "" and r["U marks"] == "unlabelled" for r in rows)
    assert [float(r["G ce"]) for r in rows] == [ce[(n, "G")] for n in names]
    assert float(rows[0]["L EPE"]) == cells[("lite", "L", "epe")]["value"]
    saved = json.loads((tmp_path / "study.json").read_text())
    assert not any(c["test"] in ("U", "G") and c["metric"] in ("epe", "d1") for c in saved["cells"])
    print("study-unlabelled CE:", {f"{n}/{t}": round(v, 4) for (n, t), v in ce.items()},
          "EPE L:", {n: round(cells[(n, "L", "epe")]["value"], 4) for n in names})


def test_labels_true_on_a_set_without_ground_truth_is_one_line_error_before_training(setup, tmp_path, capsys):
    root, study = setup
    study = json.loads(json.dumps(study))
    study["test_sets"][1]["labels"] = True
    study["models"].append({"name": "to-train", "train": {"model": {"arch": "hmsmnet_tiny"},
                                                          "data": {"train": LABELLED}}})

    def no_training(*args, **kwargs):
        raise AssertionError("nothing may be trained before the labels are checked")

    with pytest.raises(RsadaptError, match=r"test set 'U' says \"labels\": true, but list:.*pairs\.txt has no") as exc:
        run_study(study, tmp_path / "o", train_fn=no_training)
    assert "\n" not in str(exc.value) and not (tmp_path / "o").exists()
    path = tmp_path / "s.json"
    path.write_text(json.dumps(study))
    assert main(["study", "--config", str(path), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rsadapt: error:") and "'U'" in err
    # and an unlabelled set with nothing label-free to measure, or a non-boolean labels, are refused too
    study["test_sets"][1]["labels"] = False
    study["predict"] = False
    with pytest.raises(RsadaptError, match="'U'.*no labels and \"predict\" is off"):
        run_study(study, tmp_path / "o3", train_fn=no_training)
    study["test_sets"][1]["labels"] = "no"
    with pytest.raises(RsadaptError, match=r"test_sets\[1\]\.labels must be true or false, got 'no'"):
        parse_study(study)


def test_tables_and_scatter_skip_unlabelled_sets_even_with_injected_numbers(tmp_path):
    rows = [Row("sup", "a", "synth:x", "supervised"), Row("uns", "a", "synth:x", "unsupervised")]
    results = {(r.name, t): {"epe": 1.0 + i, "d1": 0.1} for i, r in enumerate(rows) for t in ("L", "U")}
    table = build_table(rows, ["L", "U"], results, {("sup", "U"): True}, unlabelled={"U"})
    assert all(not c.labelled and math.isnan(c.value) and c.rank is None
               for (_, t, _), c in table.items() if t == "U")
    assert isinstance(table[("sup", "L", "epe")], Cell) and table[("sup", "L", "epe")].rank == 1
    assert [p["test"] for p in scatter_points(rows, ["L", "U"], table)] == ["L"]
    cfg = parse_study({"models": [{"model": "x.y", "name": "sup"}],
                       "test_sets": [{"name": "L", "spec": LABELLED}, {"name": "U", "spec": GF7_LIKE, "labels": False}],
                       "predict": {"distance": False}})
    run_study(cfg, tmp_path, results={("sup", "L"): {"epe": 2.0, "d1": 0.2, "ce": 1.0},
                                      ("sup", "U"): {"epe": 9.0, "d1": 0.9, "ce": 3.0}}, in_domain={})
    main_row = _parse_markdown((tmp_path / "study.md").read_text(), 0, header=True)[1]
    assert main_row[3:] == ["**2.000**", "**20.00**", "—", "—"]
    assert _parse_markdown((tmp_path / "study.md").read_text(), 2, header=True)[1] == ["sup", "1.000 (1)", "3.000 (1)"]


def _bench_domains():
    spec = importlib.util.spec_from_file_location("bench_domains", ROOT / "benchmarks" / "bench_domains.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_domains_study_config_is_bench_domains_four_domains_and_shipped_models():
    from rsadapt import zoo
    from rsadapt.study import load_study

    path = ROOT / "benchmarks" / "studies" / "domains.json"
    cfg = load_study(path)
    assert [m.model for m in cfg.models] == ["hmsmnet_lite.us3d", "hmsmnet_lite.synth", "cfnet_lite.synth"]
    assert all(m.model in zoo.list_tags() for m in cfg.models)
    bench = _bench_domains()
    assert [t.name for t in cfg.test_sets] == list(bench.DOMAINS)
    for t in cfg.test_sets:  # the same specs, relative to the repository root
        kind, _, rest = t.spec.partition(":")
        assert f"{kind}:{(ROOT / rest).resolve()}" == bench.DOMAINS[t.name].replace(str(bench.SHARED),
                                                                                   str(bench.SHARED.resolve()))
    assert [t.labels for t in cfg.test_sets] == [True, False, False, False]
    assert cfg.max_samples == 4 and (cfg.predict.ce, cfg.predict.distance, cfg.predict.max_pairs) == (True, False, 3)
    if not (ROOT.parent / "shared" / "data").is_dir():
        pytest.skip("../shared/data absent: the datasets' own ground-truth flags are not checked")
    import os

    here = os.getcwd()
    os.chdir(ROOT)
    try:
        assert [dataset_has_labels(t.spec) for t in cfg.test_sets] == [True, False, False, False]
        # the US3D model learnt from the labelled tiles' texture: in-domain on Jacksonville, not elsewhere
        from rsadapt.study import study_domains

        marks = study_domains(cfg)
        assert {k for k, v in marks.items() if v} == {("hmsmnet_lite.us3d", "JAX labelled"),
                                                      ("hmsmnet_lite.us3d", "JAX unlabelled")}
    finally:
        os.chdir(here)


def test_docs_show_the_domains_config_as_shipped():
    import re

    text = (ROOT / "docs" / "accuracy.md").read_text()
    assert "`rsadapt study --config benchmarks/studies/domains.json --out runs/study-domains`" in text
    blocks = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", text, re.S)]
    assert json.loads((ROOT / "benchmarks" / "studies" / "domains.json").read_text()) in blocks
