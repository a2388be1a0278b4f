"""``rsadapt recommend``: each score and descriptor on a constructed case whose answer is known, the domain
distance (identical domains first), the rank statistics, and the verb's bad inputs (one line, exit 2)."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.recommend import (combine, domain_distance, group_distance, pair_scores, pairwise_agreement,
                               profile_dataset, ranks, spearman)
from rsadapt.recommend.descriptors import (disparity_range, granulometry, power_spectrum, radiometry,
                                           sgbm_disparity)
from rsadapt.recommend.profile import DomainProfile, crop_windows

TARGET = "synth:cn-dense+wv3:4:500?size=96"
SAME = "synth:cn-dense+wv3:4:0?size=96"
OTHERS = ("synth:us-suburban+wv3:4:0?size=96", "synth:rural+gf7:4:0?size=96&bands=0,0,0")


# -- rank statistics --------------------------------------------------------------------------------------
def test_spearman_and_pairwise_agreement_on_known_orders():
    assert spearman([1, 2, 3, 4], [10, 30, 40, 90]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # one adjacent swap among 4: rho = 1 - 6*2/(4*15) = 0.8; 5 of 6 pairs agree
    assert spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert pairwise_agreement([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(5 / 6)
    assert list(ranks([5.0, 1.0, 5.0, 2.0])) == [3.5, 1.0, 3.5, 2.0]
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3])) and np.isnan(spearman([1], [2]))


# -- descriptors with known answers -------------------------------------------------------------------------
def test_granulometry_puts_squares_in_the_size_class_that_removes_them():
    field = np.zeros((96, 96), np.float32)
    for y in range(4, 90, 16):
        for x in range(4, 90, 16):
            field[y:y + 7, x:x + 7] = 10.0  # 7-px objects: kept by 3/5 px openings, removed by the 9 px one
    spectrum = granulometry(field)
    assert spectrum.sum() == pytest.approx(1.0)
    assert spectrum[2] == pytest.approx(1.0) and spectrum[[0, 1, 3, 4, 5]].max() == pytest.approx(0.0)
    big = np.zeros((96, 96), np.float32)
    big[20:60, 20:60] = 3.0  # 40 px: survives every opening
    assert granulometry(big)[-1] == pytest.approx(1.0)


def test_power_spectrum_of_a_blurred_image_loses_its_high_frequencies():
    import cv2

    rng = np.random.default_rng(0)
    noise = rng.normal(size=(128, 128)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), 2.0)
    sharp, soft = power_spectrum(noise), power_spectrum(blurred)
    assert sharp[-1] - soft[-1] > 2.0  # orders of magnitude less power near 1/2 cycle/px
    assert np.ptp(sharp[2:]) < 0.5  # white noise: flat (the lowest bands hold a handful of samples at 128 px)


def test_radiometry_is_the_distribution_shape_not_the_sensor_gain():
    ramp = np.linspace(0.0, 1.0, 64 * 64, dtype=np.float64).reshape(64, 64)
    grey = np.repeat(ramp[..., None], 3, axis=2) * 200 + 10
    r = radiometry(grey, 8)
    # uniform gray levels: the 5 % quantile sits (0.05 - 0.5) / sqrt(1/12) standard deviations below the mean
    assert r[0] == pytest.approx((0.05 - 0.5) * np.sqrt(12), abs=1e-2) and r[2] == pytest.approx(0.0, abs=1e-2)
    assert r[5] == pytest.approx(200 / np.sqrt(12) / 110, rel=1e-2) and r[6] == pytest.approx(0.0) and r[7] == 3
    # another gain (an 11-bit sensor seeing the same scene) changes nothing; colour raises the spread
    assert radiometry(grey * 8, 11) == pytest.approx(r)
    colour = grey.copy()
    colour[..., 0] *= 1.5
    assert radiometry(colour, 8)[6] > 0.1


def test_sgbm_disparity_range_finds_a_known_shift_in_both_signs():
    import cv2

    rng = np.random.default_rng(1)
    left = cv2.GaussianBlur(rng.uniform(0, 255, (96, 96)).astype(np.float32), (0, 0), 1.0)[..., None]
    for d in (6, -9):
        right = np.roll(left, -d, axis=1)  # left pixel x sits at x - d in the right view
        disp, valid = sgbm_disparity(left, right, 8, (-32, 32))
        p2, p50, p98, spread, share = disparity_range(disp, valid)
        assert p50 == pytest.approx(d, abs=0.5) and spread < 2.0 and share > 0.5


def test_crop_windows_tile_large_images_and_keep_small_ones_whole():
    assert crop_windows(100, 80, 256, 4) == [(0, 0, 100, 80)]
    wins = crop_windows(1024, 1024, 256, 4)
    assert len(wins) == 4 and all(h == w == 256 for _, _, h, w in wins) and len(set(wins)) == 4


# -- the distance -----------------------------------------------------------------------------------------
def test_group_distance_is_zero_within_a_domain_and_the_shift_in_std_units_between():
    rng = np.random.default_rng(2)
    a, b = rng.normal(0, 1, (400, 3)), rng.normal(0, 1, (400, 3))
    assert group_distance(a, b) < 0.1
    shifted = b + np.array([3.0, 3.0, 3.0])
    assert group_distance(a, shifted) == pytest.approx(3.0, abs=0.2)
    # a feature constant in both domains is measured against 5 % of its magnitude, clipped at 5
    const_a, const_b = np.full((10, 1), 3.0), np.full((10, 1), 30.0)
    assert group_distance(const_a, const_b) == pytest.approx(5.0)
    assert group_distance(const_a, const_a) == 0.0


def test_domain_distance_weights_groups():
    g = lambda v: {"radiometry": np.full((4, 1), v), "gradient": np.zeros((4, 1))}  # noqa: E731
    t = DomainProfile("t", g(1.0), 4, 3, 8)
    c = DomainProfile("c", g(2.0), 4, 3, 8)
    d = domain_distance(t, c)
    assert d["gradient"] == 0.0 and d["total"] == pytest.approx(d["radiometry"] / 2)
    assert domain_distance(t, c, {"gradient": 0.0})["total"] == pytest.approx(d["radiometry"])


def test_identical_domain_ranks_first_among_training_sets():
    from rsadapt.recommend import recommend_training_sets

    rec = recommend_training_sets(TARGET, [*OTHERS, SAME], max_pairs=4, encoder="auto")
    assert [r["name"] for r in rec.rows][0] == SAME
    assert rec.rows[0]["distance"] < 0.5 * rec.rows[1]["distance"]
    assert set(rec.rows[0]["groups"]) >= {"radiometry", "gradient", "spectrum", "objects", "disparity"}


def test_profile_never_reads_ground_truth():
    from rsadapt.api import load_dataset

    ds = load_dataset(TARGET)
    seen = []
    original = ds.__class__.__getitem__

    class Spy(ds.__class__):
        def __getitem__(self, i):
            sample = original(self, i)
            seen.append("disp" in sample)
            return sample

    ds.__class__ = Spy
    ds.gt = False
    profile_dataset(ds, max_pairs=2)
    assert seen and not any(seen)


# -- label-free model scores ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pair():
    from rsadapt.api import load_dataset

    s = load_dataset("synth:us-suburban+wv3:1:3?size=96")[0]
    return s


def test_a_matching_prediction_beats_a_constant_and_a_noisy_one(pair):
    model = SimpleNamespace(disp_range=(-48, 48))
    truth_l = torch.nan_to_num(pair["disp"])[None]
    truth_r = torch.nan_to_num(pair["disp_right"])[None]
    const = torch.full_like(truth_l, float(truth_l.median()))
    noise = truth_l + 4 * torch.randn(truth_l.shape, generator=torch.Generator().manual_seed(0))
    noise_r = truth_r + 4 * torch.randn(truth_r.shape, generator=torch.Generator().manual_seed(1))
    at_bound = torch.full_like(truth_l, -48.0)
    s = {name: pair_scores(model, pair["left"], pair["right"], 8, d_left=dl, d_right=dr)
         for name, (dl, dr) in {"truth": (truth_l, truth_r), "const": (const, const),
                                "noise": (noise, noise_r), "bound": (at_bound, at_bound)}.items()}
    # CE: the truth is consistent up to its occlusions (11 % of this pair), noise is not
    assert s["truth"]["ce"] < 1.0 and s["noise"]["ce"] > 5 * s["truth"]["ce"]
    # ...but any constant is exactly consistent: CE alone cannot flag it, the census residual does
    assert s["const"]["ce"] == pytest.approx(0.0, abs=1e-6)
    assert s["truth"]["census"] < s["const"]["census"] - 0.1
    assert s["truth"]["census"] < s["noise"]["census"]
    assert s["bound"]["bounds"] == 1.0 and s["truth"]["bounds"] < 0.05
    combined = combine(s)
    assert min(combined, key=combined.get) == "truth"
    assert combined["const"] > combined["truth"] and combined["bound"] == max(combined.values())


def test_combine_ranks_by_ce_with_census_and_bounds_as_guards():
    scores = {"a": {"ce": 1.0, "census": 0.20, "bounds": 0.0000}, "b": {"ce": 1.1, "census": 0.20, "bounds": 0.0001}}
    c = combine(scores)
    assert c["a"] == 0.0 and c["b"] == pytest.approx(0.1 / 0.5)  # CE spread under the 0.5 px floor
    # a census residual within 0.05 of the best does not count; beyond it, one unit per 0.02
    scores["c"] = {"ce": 0.5, "census": 0.24, "bounds": 0.0}
    scores["d"] = {"ce": 0.5, "census": 0.30, "bounds": 0.0}
    c = combine(scores)
    assert min(c, key=c.get) == "c" and c["d"] == pytest.approx(c["c"] + (0.30 - 0.20 - 0.05) / 0.02)
    scores["e"] = {"ce": 0.5, "census": 0.20, "bounds": 0.10}  # 10 % of the pixels at the range ends
    assert combine(scores)["e"] == pytest.approx((0.10 - 0.02) / 0.02)


def test_zoo_scoring_ranks_models_and_serves_another_band_count(tmp_path):
    import rsadapt
    from rsadapt.recommend import recommend_models

    torch.manual_seed(0)
    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                          normalization="image")
    rsadapt.save_pretrained(model, tmp_path / "m", training=rsadapt.card.Training(data=[SAME], manner="supervised"))
    tag = f"local-dir:{tmp_path / 'm'}"
    rec = recommend_models(TARGET, [tag], max_pairs=1, crop=64, distance=True, encoder="none")
    row = rec.rows[0]
    assert row["rank"] == 1 and np.isfinite([row["ce"], row["census"], row["bounds"]]).all()
    # one model: nothing to compare its CE or census with; only its own share at the range ends can count
    assert row["combined"] == pytest.approx(max(0.0, row["bounds"] - 0.02) / 0.02)
    assert row["train_set"] == SAME and np.isfinite(row["distance"])
    pan = recommend_models("synth:cn-dense+gf7:1:0?size=64", [tag], max_pairs=1, crop=64, distance=False)
    # a 1-band sensor: the 3-band model is scored through its refitted input conv, and the row says so
    assert "error" not in pan.rows[0] and np.isfinite(pan.rows[0]["ce"])
    assert pan.rows[0]["note"] == "input convs refitted from 3 to 1 band(s)"


def test_zoo_scoring_refuses_an_unknown_encoder_before_scoring_any_model(tmp_path, monkeypatch):
    """A mistyped --encoder is a one-line error naming it, raised before the (slow) model scoring."""
    import rsadapt
    from rsadapt.recommend import core, recommend_models

    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                          normalization="image")
    rsadapt.save_pretrained(model, tmp_path / "m", training=rsadapt.card.Training(data=[SAME], manner="supervised"))
    scored = []
    monkeypatch.setattr(core, "model_scores", lambda *a, **k: scored.append(a) or {})
    with pytest.raises(RsadaptError) as err:
        recommend_models(TARGET, [f"local-dir:{tmp_path / 'm'}"], max_pairs=1, crop=64, distance=True,
                         encoder="no-such-model.tag")
    assert "no-such-model.tag" in str(err.value) and "\n" not in str(err.value)
    assert scored == []


def test_zoo_scoring_reads_the_target_pairs_once_for_every_model(tmp_path, monkeypatch):
    """Two models, two target pairs: the target's pairs are read twice (once each), not four times."""
    import rsadapt
    from rsadapt.recommend import core, recommend_models

    tags = []
    for i in range(2):
        torch.manual_seed(i)
        model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                              normalization="image")
        rsadapt.save_pretrained(model, tmp_path / f"m{i}", training=rsadapt.card.Training(data=[SAME],
                                                                                           manner="supervised"))
        tags.append(f"local-dir:{tmp_path / f'm{i}'}")
    opened = core._open_target

    def counting(target):
        spec, dataset = opened(target)

        class Counted:
            reads = 0

            def __len__(self):
                return len(dataset)

            def __getitem__(self, i):
                Counted.reads += 1
                return dataset[i]

        counting.dataset = Counted()
        return spec, counting.dataset

    monkeypatch.setattr(core, "_open_target", counting)
    rec = recommend_models(TARGET, tags, max_pairs=2, crop=64, distance=False)
    assert len(rec.rows) == 2 and all(np.isfinite(r["ce"]) for r in rec.rows)
    assert counting.dataset.reads == 2


# -- the verb --------------------------------------------------------------------------------------------
def _write_folder(root, spec, n):
    from rsadapt.api import load_dataset
    from rsadapt.io import write_tiff

    ds = load_dataset(spec)
    for view in ("left", "right"):
        (root / view).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        s = ds[i]
        for view in ("left", "right"):
            write_tiff(root / view / f"p{i}.tif", s[view].numpy().transpose(1, 2, 0).round().astype(np.uint8))


def test_verb_on_a_users_folder_writes_ranking_json_and_plot(tmp_path, capsys):
    _write_folder(tmp_path / "mine", TARGET, 3)
    out = tmp_path / "rec.json"
    code = main(["recommend", "--target", f"folder:{tmp_path / 'mine'}", "--candidates", OTHERS[0], SAME,
                 "--max-pairs", "3", "--encoder", "none", "--json-out", str(out), "--plot", str(tmp_path / "rec.png"),
                 "--quiet"])
    text = capsys.readouterr().out
    assert code == 0
    data = json.loads(out.read_text())
    assert data["mode"] == "candidates" and [r["name"] for r in data["ranking"]] == [SAME, OTHERS[0]]
    assert data["ranking"][0]["distance"] < data["ranking"][1]["distance"]
    assert (tmp_path / "rec.png").stat().st_size > 1000
    assert text.index(SAME) < text.index(OTHERS[0])  # the table lists the closest first


@pytest.mark.parametrize("argv, needle", [
    (["--target", "nosuch:x", "--candidates", SAME], "unknown dataset kind 'nosuch'"),
    (["--target", TARGET, "--candidates", "synth:nowhere:2"], "unknown region preset 'nowhere'"),
    (["--target", TARGET], "one of the arguments --zoo --candidates is required"),
    (["--target", TARGET, "--candidates"], "expected at least one argument"),
    (["--target", TARGET, "--zoo", "nosuch.tag"], "unknown zoo tag 'nosuch.tag'"),
    (["--target", TARGET, "--candidates", SAME, SAME], "given twice"),
    (["--target", TARGET, "--candidates", SAME, "--plot", "x.bmpx"], "unknown image type"),
    (["--target", TARGET, "--candidates", SAME, "--json-out", "/nonexistent-dir/r.json"], "does not exist"),
    (["--target", TARGET, "--candidates", SAME, "--max-pairs", "0"], "--max-pairs 0"),
    (["--target", TARGET, "--zoo", "--crop", "-5"], "--crop -5 must be ≥ 0"),
    (["--target", TARGET, "--candidates", SAME, "--weights", "height=2"], "'height=2' is not GROUP=W"),
    (["--target", TARGET, "--candidates", SAME, "--weights", "disparity=x"], "weight 'x' of disparity"),
])
def test_bad_inputs_are_one_line_errors(argv, needle, capsys):
    try:
        code = main(["recommend", *argv, "--quiet"])
    except SystemExit as exc:  # argparse's own usage errors (the CLI's parser prints one line too)
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rsadapt: error:") and needle in err, err


def test_weights_select_the_groups_of_the_distance(tmp_path, capsys):
    out = tmp_path / "w.json"
    assert main(["recommend", "--target", TARGET, "--candidates", SAME, OTHERS[0], "--max-pairs", "2",
                 "--encoder", "none", "--weights", "disparity=1,radiometry=0,gradient=0,spectrum=0,objects=0",
                 "--json-out", str(out), "--quiet"]) == 0
    ranking = json.loads(out.read_text())["ranking"]
    assert all(r["distance"] == pytest.approx(r["groups"]["disparity"]) for r in ranking)
    capsys.readouterr()


def test_a_failed_run_leaves_an_existing_json_intact(tmp_path, capsys):
    out = tmp_path / "rec.json"
    out.write_text('{"keep": 1}')
    assert main(["recommend", "--target", "nosuch:x", "--candidates", SAME, "--json-out", str(out)]) == 2
    assert json.loads(out.read_text()) == {"keep": 1}
    capsys.readouterr()


def test_empty_candidate_list_in_the_api_is_an_error():
    from rsadapt.recommend import recommend_training_sets

    with pytest.raises(RsadaptError, match="no candidate"):
        recommend_training_sets(TARGET, [])


def test_json_means_stdout_as_in_every_verb_and_json_out_the_same_document(tmp_path, capsys):
    argv = ["recommend", "--target", TARGET, "--candidates", SAME, OTHERS[0], "--max-pairs", "2", "--encoder", "none",
            "--quiet"]
    out = tmp_path / "rec.json"
    assert main([*argv, "--json", "--json-out", str(out)]) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)  # stdout is the JSON document alone, no table
    assert printed == json.loads(out.read_text())
    assert [r["name"] for r in printed["ranking"]] == [SAME, OTHERS[0]]
    # the old spelling `--json OUT` still writes the file, with a deprecation warning
    old = tmp_path / "old.json"
    assert main([*argv, "--json", str(old)]) == 0
    captured = capsys.readouterr()
    assert "deprecated" in captured.err and json.loads(old.read_text())["ranking"] == printed["ranking"]
    assert main([*argv, "--json", str(old), "--json-out", str(out)]) == 2
    assert "give --json-out only" in capsys.readouterr().err
