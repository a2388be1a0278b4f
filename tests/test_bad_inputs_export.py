"""Bad inputs of export, train and recommend (issue 24, in the style of tests/test_bad_inputs.py): each
exits 2 with exactly one stderr line starting ``rsadapt: error:`` that names the flag, key or value, no
traceback, and leaves every file that existed before byte-identical (no temp file left either). Also:
outputs in a read-only folder are refused before the work, ``--dynamic`` on a network that pins its
size is refused before tracing, and an export prints nothing but its result."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from test_faults import assert_one_error, run_cli, snapshot, tmpfs

TINY = ["--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image"]
EXPORT = ["export", *TINY]
TARGET = "synth:rural:1:0?size=32"
RECOMMEND = ["recommend", "--target", TARGET, "--candidates", "synth:rural:1:1?size=32", "--max-pairs", "1",
             "--encoder", "none", "--quiet"]
DEEP = "[" * 5000 + "]" * 5000
BIG = str(2 ** 70)


def _build(w: Path) -> None:
    (w / "old.onnx").write_bytes(b"previous export\n")
    (w / "old.pt").write_bytes(b"previous export\n")
    (w / "old.json").write_text('{"keep": 1}\n')
    (w / "afile").write_text("a regular file\n")
    base = {"model": {"arch": "hmsmnet_tiny"}, "data": {"train": "synth:rural:2:0?size=32"}, "epochs": 1}
    (w / "c_ok.json").write_text(json.dumps(base))
    # deep enough for copy.deepcopy's recursion, not for the JSON parser's
    (w / "c_deep.json").write_text(json.dumps({**base, "loss": {"x": json.loads("[" * 600 + "]" * 600)}}))


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    w = tmp_path_factory.mktemp("bad_inputs_export")
    _build(w)
    return w


# (id, argv with {w} for the workspace, fragment the error line must contain, extra environment)
CASES = [
    ("export-in-chans-0", EXPORT + ["--in-chans", "0", "--size", "32", "32", "--out", "{w}/old.onnx"],
     "--in-chans must be a positive number of bands, got 0", {}),
    ("export-in-chans-negative", EXPORT + ["--in-chans", "-3", "--size", "32", "32", "--format", "torchscript",
                                           "--out", "{w}/old.pt"], "got -3", {}),
    ("export-size-100000", EXPORT + ["--size", "100000", "100000", "--out", "{w}/old.onnx"],
     "--size 100000 100000", {"RSADAPT_MEMORY_LIMIT": "8G"}),
    ("export-size-over-the-limit", EXPORT + ["--size", "512", "512", "--format", "torchscript",
                                             "--out", "{w}/old.pt"], "$RSADAPT_MEMORY_LIMIT",
     {"RSADAPT_MEMORY_LIMIT": "16M"}),
    ("export-dynamic-pinned-size", EXPORT + ["--size", "32", "32", "--dynamic", "--out", "{w}/old.onnx"],
     "hmsmnet_tiny: cannot export with dynamic height/width (it pads", {}),
    ("recommend-weight-nan", RECOMMEND + ["--weights", "radiometry=nan", "--json-out", "{w}/old.json"],
     "weight 'nan' of radiometry must be a finite number", {}),
    ("recommend-weight-inf", RECOMMEND + ["--weights", "gradient=1,spectrum=inf", "--json-out", "{w}/old.json"],
     "weight 'inf' of spectrum", {}),
    ("train-set-deep-json", ["train", "--config", "{w}/c_ok.json", "--set", "model.kwargs.x=" + DEEP,
                             "--print-config"], "--set model.kwargs.x=[[[", {}),
    ("train-set-deep-json-run", ["train", "--config", "{w}/c_ok.json", "--set", "loss.x=" + DEEP,
                                 "--out", "{w}/run"], "more than 32 levels deep", {}),
    ("train-deep-config-file", ["train", "--config", "{w}/c_deep.json", "--print-config"], "config: loss.x[0]", {}),
    ("train-set-seed-2**70", ["train", "--config", "{w}/c_ok.json", "--set", f"seed={BIG}", "--print-config"],
     f"seed must be an integer in [0, 4294967295], got {BIG}", {}),
    ("train-set-seed-negative", ["train", "--config", "{w}/c_ok.json", "--set", "seed=-1", "--print-config"],
     "seed must be an integer in [0, 4294967295], got -1", {}),
    ("train-set-int-over-int64", ["train", "--config", "{w}/c_ok.json", "--set", f"epochs={BIG}", "--print-config"],
     "epochs must be an integer in", {}),
    ("train-out-is-file", ["train", "--config", "{w}/c_ok.json", "--out", "{w}/afile"], "afile", {}),
    ("train-out-under-file", ["train", "--config", "{w}/c_ok.json", "--out", "{w}/afile/run"], "afile", {}),
]


def test_the_table_covers_every_item():
    assert len({c[0] for c in CASES}) == len(CASES)
    assert {c[1][0] for c in CASES} == {"export", "train", "recommend"}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, workspace, capfd, monkeypatch):
    name, argv, fragment, env = case
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    before = snapshot(workspace)
    rc, out, err = run_cli([a.replace("{w}", str(workspace)) for a in argv], capfd)
    assert_one_error(rc, err, fragment)
    assert snapshot(workspace) == before, (name, sorted(set(snapshot(workspace)) ^ set(before)))


def test_the_accepted_values_next_to_the_refused_ones_still_pass(workspace, capfd):
    rc, out, err = run_cli(["train", "--config", workspace / "c_ok.json", "--set", "seed=4294967295",
                            "--set", "model.kwargs.x=" + "[" * 31 + "]" * 31, "--print-config"], capfd)
    assert rc == 0 and err == "", err
    printed = json.loads(out)
    assert printed["seed"] == 2 ** 32 - 1 and printed["model"]["kwargs"]["x"] == json.loads("[" * 31 + "]" * 31)


def test_recommend_api_refuses_a_nan_weight():
    from rsadapt.errors import RsadaptError
    from rsadapt.recommend import recommend_training_sets

    with pytest.raises(RsadaptError, match="weight of radiometry must be a finite number"):
        recommend_training_sets(TARGET, ["synth:rural:1:1?size=32"], encoder=None,
                                weights={"radiometry": float("nan")})


# -- refused before the work ----------------------------------------------------------------------------
def test_dynamic_on_a_network_that_pins_its_size_is_refused_before_tracing(tmp_path, capfd, monkeypatch):
    from rsadapt import export

    calls = []

    def record(what):
        def called(*args, **kwargs):
            calls.append(what)
            raise AssertionError(f"{what} ran before the refusal")
        return called

    monkeypatch.setattr(export, "_to_onnx", record("tracing"))
    monkeypatch.setattr(export, "example_inputs", record("the example pair"))
    rc, _, err = run_cli(EXPORT + ["--size", "32", "32", "--dynamic", "--out", tmp_path / "m.onnx"], capfd)
    assert_one_error(rc, err, "use --static", "Python branches on the size")
    assert calls == [] and list(tmp_path.iterdir()) == []


def test_the_memory_estimate_counts_the_pair_and_the_cost_volume():
    import rsadapt
    from rsadapt import export

    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=3),
                          disp_range=(-16, 16), normalization="image")
    # 4 copies of 2 views x 3 bands x 100000^2 float32 + (32/4 candidates x 25000^2 x 64 bytes)
    assert export.memory_bytes(model, 100000, 100000) == 4 * 2 * 3 * 10 ** 10 * 4 + 8 * 25000 ** 2 * 64
    assert export.memory_bytes(model, 64, 64) == 4 * 2 * 3 * 64 * 64 * 4 + 8 * 16 * 16 * 64


@pytest.fixture
def readonly_dir(tmp_path):
    """A folder holding ``old.json`` where nothing can be created: chmod 555 for a user; for root (who
    writes anywhere) a tmpfs remounted read-only; skipped where neither works."""
    folder = tmp_path / "ro"

    def populate(path):
        (path / "old.json").write_text('{"keep": 1}\n')

    if os.geteuid() != 0:
        folder.mkdir()
        populate(folder)
        folder.chmod(0o555)
        try:
            yield folder
        finally:
            folder.chmod(0o755)
    else:
        with tmpfs(folder, "64k", readonly_after=populate) as path:
            yield path


def _spy(monkeypatch, module, name):
    calls = []

    def refuse(*args, **kwargs):
        calls.append(name)
        raise AssertionError(f"{name} ran although its output cannot be written")

    monkeypatch.setattr(module, name, refuse)
    return calls


@pytest.mark.parametrize("where", ["new-run-dir", "the-folder-itself"])
def test_train_out_in_a_read_only_folder_is_refused_before_training(readonly_dir, workspace, capfd, monkeypatch,
                                                                     where):
    import rsadapt.train

    calls = _spy(monkeypatch, rsadapt.train, "run_training")
    out = readonly_dir / "run" if where == "new-run-dir" else readonly_dir
    before = snapshot(readonly_dir)
    rc, _, err = run_cli(["train", "--config", workspace / "c_ok.json", "--out", out], capfd)
    assert_one_error(rc, err, f"--out {out}", "not writable" if os.geteuid() else "read-only file system")
    assert calls == [] and snapshot(readonly_dir) == before


@pytest.mark.parametrize("flag, name", [("--json-out", "old.json"), ("--json-out", "new.json"),
                                        ("--plot", "rank.png")])
def test_recommend_outputs_in_a_read_only_folder_are_refused_before_the_ranking(readonly_dir, capfd, monkeypatch,
                                                                                 flag, name):
    import rsadapt.recommend

    calls = _spy(monkeypatch, rsadapt.recommend, "recommend_training_sets")
    out = readonly_dir / name
    before = snapshot(readonly_dir)
    rc, _, err = run_cli(RECOMMEND + [flag, out], capfd)
    assert_one_error(rc, err, f"{flag} {out}", str(readonly_dir))
    assert calls == [] and snapshot(readonly_dir) == before


def test_recommend_write_failure_is_one_line_and_keeps_the_old_file(tmp_path, capfd, monkeypatch):
    """The ranking ran, then the disk is full: the old JSON stays, no temp file, one error line."""
    import errno

    out = tmp_path / "rank.json"
    out.write_text('{"keep": 1}\n')
    real = Path.write_text

    def full(self, *args, **kwargs):
        if self.parent == tmp_path:
            real(self, "partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    before = snapshot(tmp_path)
    rc, _, err = run_cli(RECOMMEND + ["--json-out", out], capfd)
    assert_one_error(rc, err, str(out), "no space left on the device")
    assert snapshot(tmp_path) == before


# -- nothing but the result -----------------------------------------------------------------------------
_TWO_EXPORTS = """
import sys
from rsadapt.cli.main import main
tiny = ["--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image", "--size", "32", "32"]
for fmt, out in (("torchscript", "m.pt"), ("onnx", "m.onnx")):
    if main(["export", *tiny, "--static", "--format", fmt, "--out", out]) != 0:
        sys.exit(1)
"""


def test_an_export_prints_its_result_and_nothing_on_stderr(tmp_path):
    """No "torchvision is not installed" lines (ONNX), no oneDNN TF32 note relabelled as a warning
    (TorchScript). In a fresh process: torch prints some of these once per process."""
    pytest.importorskip("onnxscript")
    proc = subprocess.run([sys.executable, "-c", _TWO_EXPORTS], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["format"] for r in results] == ["torchscript", "onnx"]
    assert all(max(r["max_abs_diff_px"].values()) <= 1e-3 for r in results)
    assert (tmp_path / "m.pt").stat().st_size > 100_000 and (tmp_path / "m.onnx").stat().st_size > 100_000
