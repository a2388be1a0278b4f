"""``predict`` shared between processes (torchrun, 2 local gloo ranks) and resumed from its ledger:
batch outputs byte-identical to one process, one scene in bands bit-identical to the single-process
tiler, a killed run resumed without redoing finished scenes, a corrupt scene reported while the others
finish (issue 16)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt.io import write_tiff
from rsadapt.predict.bands import scene_bands, touching_rows
from rsadapt.predict.geometry import tile_starts
from rsadapt.predict.ledger import Ledger

ROOT = Path(__file__).resolve().parents[1]
GEOREF = {"ModelPixelScale": [0.3, 0.3, 0.0], "ModelTiepoint": [0.0, 0.0, 0.0, 500000.0, 3300000.0, 0.0]}
TILING = ["--tile", "64", "--overlap", "32", "--quiet"]
gloo = pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                          reason="torch.distributed with gloo is not available in this torch build")


def _textured(h, w, shift, seed):
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w + 16, 3)).astype(np.float32), (0, 0), 1.2)
    base = ((base - base.min()) / (base.max() - base.min()) * 240 + 10).astype(np.uint8)
    return base[:, 8:8 + w].copy(), base[:, 8 + shift:8 + shift + w].copy()


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A saved tiny model (the same weights in every process) and five small scenes, one of them corrupt."""
    w = tmp_path_factory.mktemp("dist")
    torch.manual_seed(0)
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image").eval()
    rsadapt.save_pretrained(model, w / "model")
    (w / "scenes").mkdir()
    lines = []
    for i in range(4):
        left, right = _textured(72 + 8 * i, 100, 2 + i % 2, seed=i)
        left[:6, :9] = 0  # a nodata corner
        write_tiff(w / "scenes" / f"S{i}_L.tif", left, georef=GEOREF)
        write_tiff(w / "scenes" / f"S{i}_R.tif", right, georef=GEOREF)
        lines.append(f"S{i}_L.tif S{i}_R.tif")
    data = (w / "scenes" / "S0_L.tif").read_bytes()
    (w / "scenes" / "broken_L.tif").write_bytes(data[: len(data) // 3])  # truncated
    (w / "scenes" / "broken_R.tif").write_bytes((w / "scenes" / "S0_R.tif").read_bytes())
    lines.insert(1, "broken_L.tif broken_R.tif")
    (w / "scenes" / "all.txt").write_text("\n".join(lines) + "\n")
    (w / "scenes" / "good.txt").write_text("\n".join(line for line in lines if "broken" not in line) + "\n")
    left, right = _textured(300, 140, 3, seed=9)
    left[:20, :30] = 0
    write_tiff(w / "big_L.tif", left, georef=GEOREF)
    write_tiff(w / "big_R.tif", right, georef=GEOREF)
    return w


def _env(**extra):
    return dict(os.environ, OMP_NUM_THREADS="1", **extra)


def _cli(*argv, ranks: int = 0, timeout: int = 240):
    launcher = ([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"]
                if ranks else [sys.executable])
    return subprocess.run([*launcher, "-m", "rsadapt", *argv], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


def _in_process(*argv) -> int:
    """The CLI in this process, on one thread as the subprocesses (their outputs are compared byte for byte)."""
    from rsadapt.cli.main import main

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return main(list(argv))
    finally:
        torch.set_num_threads(threads)


def _rows(out_dir: Path) -> list[dict]:
    return Ledger(out_dir).entries()


@pytest.fixture(scope="module")
def single_batch(work):
    """The batch of good scenes in one process (no torchrun)."""
    out = work / "single"
    assert _in_process("predict", "--model", str(work / "model"), "--batch", str(work / "scenes" / "good.txt"),
                       "--out-dir", str(out), *TILING) == 0
    return out


def test_bands_cover_the_scene_and_each_needs_its_own_and_the_next_tile_row():
    rows = tile_starts(1000, 256, 64, 16)
    bands = scene_bands(rows)
    assert bands[0][0] == 0 and bands[-1][1] == 1000
    assert all(a[1] == b[0] and a[0] < a[1] for a, b in zip(bands, bands[1:]))
    for i, band in enumerate(bands):
        assert touching_rows(rows, band) == ([i, i + 1] if i + 1 < len(rows) else [i])


@gloo
def test_batch_on_two_processes_matches_one_and_a_corrupt_scene_is_reported(work, single_batch):
    out = work / "ddp"
    proc = _cli("predict", "--model", str(work / "model"), "--batch", str(work / "scenes" / "all.txt"),
                "--out-dir", str(out), *TILING, ranks=2)
    assert proc.returncode != 0  # one scene failed
    errors = [line for line in proc.stderr.splitlines() if line.startswith("rsadapt: error:")]
    assert len(errors) == 1 and "broken_L" in errors[0] and "Traceback" not in proc.stderr.split("rsadapt: error:")[0]
    for i in range(4):  # every other scene was written, byte for byte as one process writes it
        name = f"S{i}_L_disp.tif"
        assert (out / name).read_bytes() == (single_batch / name).read_bytes(), name
    assert not (out / "broken_L_disp.tif").exists()
    rows = _rows(out)
    scenes = {r["item"]: r for r in rows if r.get("kind") == "scene"}
    assert scenes["broken_L"]["status"] == "failed" and "broken_L.tif" in scenes["broken_L"]["error"]
    assert {r["rank"] for r in scenes.values()} == {0, 1}  # both ranks worked
    assert all(scenes[f"S{i}_L"]["status"] == "done" for i in range(4))
    (summary,) = [r for r in rows if r.get("kind") == "run"]
    assert (summary["scenes"], summary["predicted"], summary["failed"], summary["processes"]) == (5, 4, 1, 2)
    assert summary["mpx"] == pytest.approx(sum((72 + 8 * i) * 100 for i in range(4)) / 1e6)


@gloo
def test_one_scene_on_two_processes_is_bit_identical_to_one_process(work):
    ref = work / "ref"
    ref.mkdir()
    argv = ["predict", "--model", str(work / "model"), "--left", str(work / "big_L.tif"), "--right",
            str(work / "big_R.tif"), *TILING]
    assert _in_process(*argv, "--out", str(ref / "d.tif"), "--right-out", str(ref / "dr.tif"), "--confidence",
                       str(ref / "c.tif"), "--validity", str(ref / "v.tif")) == 0
    out = work / "bands"
    proc = _cli(*argv, "--out-dir", str(out), "--right-view", "--confidence", "--validity", ranks=2)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for mine, theirs in (("disp", "d"), ("disp_right", "dr"), ("confidence", "c"), ("validity", "v")):
        assert (out / f"big_L_{mine}.tif").read_bytes() == (ref / f"{theirs}.tif").read_bytes(), mine
    rows = _rows(out)
    bands = [r for r in rows if r.get("kind") == "band"]
    assert len(bands) >= 4 and {r["rank"] for r in bands} == {0, 1} and all(r["status"] == "done" for r in bands)
    assert not (out / ".parts" / "big_L").exists()  # band files removed once merged
    # a rerun finds the merged scene done and redoes nothing
    before = (out / "big_L_disp.tif").stat().st_mtime_ns
    assert _in_process(*argv, "--out-dir", str(out), "--right-view", "--confidence", "--validity") == 0
    assert (out / "big_L_disp.tif").stat().st_mtime_ns == before
    last = [r for r in _rows(out) if r.get("kind") == "run"][-1]
    assert last["predicted_bands"] == 0 and last["skipped_bands"] == len(bands)


def _one_scene_bands(work, name):
    """(model, job, out folder, settings, config) of an in-process one-scene band run into ``name``."""
    from rsadapt.predict import distributed
    from rsadapt.predict.batch import SceneJob, scene_outputs
    from rsadapt.predict.ledger import config_key

    model = rsadapt.zoo.load_model(str(work / "model"))
    out = work / name
    job = SceneJob("big_L", work / "big_L.tif", work / "big_R.tif", scene_outputs(out, "big_L"))
    settings = distributed.RunSettings(tile=64, overlap=32, progress=False)
    return model, job, out, settings, config_key(model, **settings.ledger_settings())


def test_failed_bands_are_redone_and_only_they(work, monkeypatch):
    """In one process: a band that fails is recorded; the rerun predicts the failed bands only and the
    merged output is still bit-identical to the single-process tiler."""
    from rsadapt.parallel import DistContext
    from rsadapt.predict import bands, predict_scene

    model, job, out, settings, config = _one_scene_bands(work, "resume_bands")
    real = bands._finish_band
    calls = []

    def failing(i, *args, **kwargs):
        calls.append(i)
        if i == 3 and calls.count(3) == 1:  # the first time only
            raise OSError(28, "No space left on device")
        return real(i, *args, **kwargs)

    monkeypatch.setattr(bands, "_finish_band", failing)
    first = bands.run_scene_bands(model, job, out, settings, DistContext(), config)
    assert first["failed"] > 0 and not job.outputs.disp.exists()
    n_bands = first["bands"]
    assert calls == [0, 1, 2, 3]
    second = bands.run_scene_bands(model, job, out, settings, DistContext(), config)
    assert second["failed"] == 0 and second["skipped_bands"] == 3 and calls[4:] == list(range(3, n_bands))
    predict_scene(model, job.left, job.right, work / "resume_ref.tif", tile=64, overlap=32, progress=False)
    assert job.outputs.disp.read_bytes() == (work / "resume_ref.tif").read_bytes()


# ``python -m rsadapt`` that is killed (no clean-up, exit status 137) once its second scene has created its
# prediction buffers
DIES_IN_ITS_SECOND_SCENE = """
import os, sys
from rsadapt.cli.main import main
from rsadapt.predict import scene

class Dies(scene.MemmapAccumulator):
    made = 0

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        Dies.made += 1
        if Dies.made == 2:
            os._exit(137)

scene.MemmapAccumulator = Dies
sys.exit(main(sys.argv[1:]))
"""


@gloo
def test_a_killed_run_resumes_without_redoing_finished_scenes(work, single_batch):
    out = work / "killed"
    many = work / "scenes" / "many.txt"
    lines = [f"S{i}_L.tif S{i}_R.tif" for i in range(4)]
    many.write_text("\n".join(lines) + "\n")
    cmd = [sys.executable, "-c", DIES_IN_ITS_SECOND_SCENE, "predict", "--model", str(work / "model"), "--batch",
           str(many), "--out-dir", str(out), *TILING]
    # the run dies inside its second scene (its prediction buffers left behind), as a SIGKILL would
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=180)
    assert proc.returncode == 137, proc.stderr[-3000:]
    assert [p for p in out.iterdir() if p.name.startswith(".rsadapt-")]
    done_first = {r["item"] for r in _rows(out) if r.get("status") == "done"}
    assert len(done_first) == 1
    stamps = {name: (out / f"{name}_disp.tif").stat().st_mtime_ns for name in done_first}
    proc = _cli("predict", "--model", str(work / "model"), "--batch", str(many), "--out-dir", str(out), *TILING,
                ranks=2)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = [r for r in _rows(out) if r.get("kind") == "run"][-1]
    assert summary["skipped"] == len(done_first) and summary["predicted"] == 4 - len(done_first)
    assert all((out / f"{name}_disp.tif").stat().st_mtime_ns == stamps[name] for name in done_first)  # not redone
    for i in range(4):
        assert (out / f"S{i}_L_disp.tif").read_bytes() == (single_batch / f"S{i}_L_disp.tif").read_bytes()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # the killed run's temp files are gone
    # an output changed since (its checksum no longer matches the ledger) is predicted again
    target = out / "S2_L_disp.tif"
    target.write_bytes(target.read_bytes()[:-10] + b"\0" * 10)
    assert _in_process("predict", "--model", str(work / "model"), "--batch", str(many), "--out-dir", str(out),
                       *TILING) == 0
    summary = [r for r in _rows(out) if r.get("kind") == "run"][-1]
    assert summary["predicted"] == 1 and summary["skipped"] == 3
    assert target.read_bytes() == (single_batch / "S2_L_disp.tif").read_bytes()


def test_ledger_survives_a_torn_line_and_its_tail_reads_only_what_was_appended(tmp_path):
    """A kill mid-write leaves a line without its newline: the next entry still starts a line of its
    own (it used to be glued to the torn one and lost). The progress tail returns each complete entry
    once, in time order over the ranks, and holds back a line still being written."""
    from rsadapt.predict.ledger import LedgerTail

    ledger, other = Ledger(tmp_path, rank=0), Ledger(tmp_path, rank=1)
    tail = LedgerTail(ledger)
    assert tail.read() == []
    ledger.append({"item": "a", "status": "done"})
    with open(ledger.path, "a") as fh:
        fh.write('{"item": "torn", "sta')  # killed here
    assert [r["item"] for r in tail.read()] == ["a"]
    other.append({"item": "b", "status": "done"})
    ledger.append({"item": "c", "status": "failed"})
    assert [r["item"] for r in tail.read()] == ["b", "c"]
    assert tail.read() == []
    assert [r["item"] for r in Ledger(tmp_path).entries()] == ["a", "b", "c"]
    with open(other.path, "a") as fh:  # an entry half-written right now: not returned until complete
        fh.write('{"item": "d", "time": 1e12')
    assert tail.read() == []
    with open(other.path, "a") as fh:
        fh.write("}\n")
    assert [r["item"] for r in tail.read()] == ["d"]


def test_a_failed_merge_is_counted_as_the_merge_not_as_a_band(work, monkeypatch):
    """Every band predicted, then the merge fails (disk full): the summary says so and still counts every
    band predicted; the rerun redoes the merge only."""
    from rsadapt.parallel import DistContext
    from rsadapt.predict import bands

    model, job, out, settings, config = _one_scene_bands(work, "merge_fails")
    real = bands._merge

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bands, "_merge", full_disk)
    first = bands.run_scene_bands(model, job, out, settings, DistContext(), config)
    assert first["merge_failed"] and first["failed"] == 1 and first["predicted_bands"] == first["bands"] > 1
    assert "No space left" in first["failures"]["big_L#merge"] and not job.outputs.disp.exists()
    monkeypatch.setattr(bands, "_merge", real)
    second = bands.run_scene_bands(model, job, out, settings, DistContext(), config)
    assert second["failed"] == 0 and not second["merge_failed"] and second["skipped_bands"] == first["bands"]
    assert job.outputs.disp.exists()
