"""`rsadapt adapt --teacher`: pseudo labels from a stronger model, the CE stop on the student, the
teacher recorded on the adapted card with its terms; bad teachers are one-line errors that write nothing."""
from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.cli.main import main
from rsadapt.data.synth import generate_pair
from rsadapt.io import write_tiff
from rsadapt.losses.consistency import dataset_consistency_error

TEACHER = "hmsmnet_lite.synth"  # range (-64, 64): covers the tiny student's (-16, 16)


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    root = tmp_path_factory.mktemp("target")
    for i in range(2):
        pair = generate_pair("us-suburban", "wv3", size=128, seed=60 + i)
        write_tiff(root / f"T{i}_LEFT_RGB.tif", pair.left)
        write_tiff(root / f"T{i}_RIGHT_RGB.tif", pair.right)
    return root


@pytest.fixture(scope="module")
def student(tmp_path_factory):
    torch.manual_seed(1)
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    folder = tmp_path_factory.mktemp("s") / "student"
    zoo.save_pretrained(model, folder, tag="s")
    return folder


def _adapt(target, model, out, *extra):
    return main(["adapt", "--dataset", f"us3d:{target}", "--model", model, "--out", str(out), "--steps", "2",
                 "--eval-every", "2", "--crop", "64", "--val-crop", "96", "--quiet", *extra])


def _restricted_teacher(tmp_path, license_text: str):
    folder = tmp_path / "teacher"
    shutil.copytree(zoo.resolve(TEACHER), folder)
    card = json.loads((folder / "card.json").read_text())
    card["license"] = license_text
    (folder / "card.json").write_text(json.dumps(card))
    return folder


def test_teacher_labels_the_pairs_and_the_student_keeps_its_own_ce_stop(target, student, tmp_path):
    teacher_dir = _restricted_teacher(tmp_path, "not stated by the authors")
    out = tmp_path / "taught"
    assert _adapt(target, f"local-dir:{student}", out, "--teacher", f"local-dir:{teacher_dir}") == 0
    report = json.loads((out / "report.json").read_text())
    assert report["teacher"] == f"local-dir:{teacher_dir}"
    # the pseudo labels are the teacher's left-right consistent prediction on the re-aligned pair
    teacher = zoo.load_model(f"local-dir:{teacher_dir}").eval()
    start = zoo.load_model(f"local-dir:{student}").eval()
    sample = rsadapt.load_dataset(f"us3d:{out / 'sources'}?gt=0")[0]
    pseudo = rsadapt.io.read_disparity(out / "sources" / f"{report['pairs'][0]}_LEFT_DSP.tif", None)
    with torch.inference_mode():
        by_teacher = teacher(sample["left"][None], sample["right"][None]).disparity[0, 0].numpy()
        by_student = start(sample["left"][None], sample["right"][None]).disparity[0, 0].numpy()
    ok = np.isfinite(pseudo)
    assert ok.mean() > 0.3
    assert np.median(np.abs(pseudo[ok] - by_teacher[ok])) < 0.1  # (the sources are written as whole DN)
    assert np.median(np.abs(pseudo[ok] - by_student[ok])) > 1.0
    # the CE stop is the student's: step 0 is the start student's CE on the re-aligned pairs
    val = rsadapt.load_dataset(f"us3d:{out / 'sources'}?gt=0&crop=96")
    assert report["ce_before"] == pytest.approx(dataset_consistency_error(start, val), rel=1e-4)
    adapted = zoo.load_model(f"local-dir:{out / 'final'}").eval()
    assert report["ce_after"] == pytest.approx(dataset_consistency_error(adapted, val), rel=1e-4)
    assert adapted.disp_range == start.disp_range and adapted.arch == "hmsmnet_tiny"
    card = adapted.card
    assert card.provenance["teacher"]["tag"] == "hmsmnet_lite.synth"
    assert card.provenance["teacher"]["sha256"] == teacher.card.weights.sha256
    assert card.training.manner == "teacher"
    assert "derived from pseudo labels of hmsmnet_lite.synth" in card.license and "not stated" in card.license
    assert "teacher" in (out / "report.md").read_text()


def test_a_permissive_teacher_leaves_the_student_licence(target, student, tmp_path):
    out = tmp_path / "taught"
    assert _adapt(target, f"local-dir:{student}", out, "--teacher", TEACHER, "--steps", "1",
                  "--eval-every", "1") == 0
    card = zoo.load_model(f"local-dir:{out / 'final'}").card
    assert card.license == "Apache-2.0" and card.provenance["teacher"]["license"] == "Apache-2.0"


def test_bad_teachers_are_one_line_errors_that_write_nothing(target, student, tmp_path, capsys, monkeypatch):
    out = tmp_path / "o"
    cases = [(["--teacher", "nosuch.tag"], "adapt --teacher nosuch.tag: unknown zoo tag"),
             # the student's range (-64, 64) is wider than the tiny teacher's (-16, 16)
             (["--model", TEACHER, "--teacher", f"local-dir:{student}"], "does not cover the student")]
    for extra, message in cases:
        args = ["adapt", "--dataset", f"us3d:{target}", "--out", str(out), "--quiet"]
        if "--model" not in extra:
            args += ["--model", f"local-dir:{student}"]
        assert main(args + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        assert not out.exists()
    # a teacher whose architecture cannot read the target's band count
    from rsadapt.plugins import get_host

    entry = get_host().models.get("hmsmnet_lite")
    monkeypatch.setattr(entry, "capabilities", dataclasses.replace(entry.capabilities, band_counts=(1,)))
    assert main(["adapt", "--dataset", f"us3d:{target}", "--out", str(out), "--quiet", "--model",
                 f"local-dir:{student}", "--teacher", TEACHER]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot read the target's 3 band(s)" in err[0], err
    assert not out.exists()
