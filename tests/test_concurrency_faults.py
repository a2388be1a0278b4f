"""Issue 24, done-when: two ``predict`` runs into one folder at once, two ``zoo publish`` into one zoo at
once, and a full disk (ENOSPC, mocked) in the middle of ``predict`` — the old outputs stay intact, no temp
file is left, and the error is one line.

Two runs into one ``--out-dir``: a run's plan removes the temp files a *killed* run left there; it must not
take those of a run still working in the folder (:mod:`rsadapt.predict.lease`). The in-process test stops
one run at a chosen point (its buffers allocated, or its outputs staged) while the other runs whole; the
subprocess tests run real processes side by side."""
from __future__ import annotations

import errno
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.cli.main import main
from rsadapt.io import read_disparity, write_disparity_tiff, write_tiff
from rsadapt.predict.ledger import Ledger
from test_predict_dist import _textured  # the same textured scenes

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A saved tiny model (the same weights in every run and process), four scenes in two lists, and the
    single-run reference outputs of each list."""
    w = tmp_path_factory.mktemp("concurrency")
    torch.manual_seed(0)
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-8, 8), normalization="image").eval()
    rsadapt.save_pretrained(model, w / "model")
    (w / "scenes").mkdir()
    for i in range(4):
        left, right = _textured(64, 96 + 16 * i, 2 + i % 2, seed=i)
        write_tiff(w / "scenes" / f"S{i}_L.tif", left)
        write_tiff(w / "scenes" / f"S{i}_R.tif", right)
    (w / "scenes" / "a.txt").write_text("S0_L.tif S0_R.tif\nS1_L.tif S1_R.tif\n")
    (w / "scenes" / "b.txt").write_text("S2_L.tif S2_R.tif\nS3_L.tif S3_R.tif\n")
    for name in ("a", "b"):
        assert _in_process(*_batch(w, name, w / "ref")) == 0
    return w


def _batch(w: Path, name: str, out: Path) -> list[str]:
    return ["predict", "--model", str(w / "model"), "--batch", str(w / "scenes" / f"{name}.txt"), "--out-dir", str(out),
            "--tile", "64", "--overlap", "32", "--right-view", "--validity", "--quiet"]


def _in_process(*argv) -> int:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return main(list(argv))
    finally:
        torch.set_num_threads(threads)


PRODUCTS = ("disp", "disp_right", "validity")


def _outputs(folder: Path, scenes=range(4)) -> dict[str, np.ndarray]:
    return {f"S{i}_L_{p}.tif": tifffile.imread(folder / f"S{i}_L_{p}.tif") for i in scenes for p in PRODUCTS}


def _hidden(folder: Path) -> list[str]:
    """Temp files (hidden names) anywhere under ``folder``, the ledger aside."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*") if p.is_file())


# -- two predicts into one folder ---------------------------------------------------------------------------
@pytest.mark.parametrize("pause_at", ["buffers", "staged outputs"])
def test_two_batch_predicts_into_one_folder_keep_each_others_temp_files(work, tmp_path, monkeypatch, pause_at):
    """Run A stops with its temp files in the folder (its accumulators, or its staged TIFFs); run B, started
    meanwhile into the same --out-dir, runs whole; then A goes on. Both finish, with the outputs of runs
    made one at a time."""
    from rsadapt.predict import scene

    out = tmp_path / "shared"
    paused, resume = threading.Event(), threading.Event()
    seen_temps: list[list[str]] = []

    def hold():
        if threading.current_thread().name == "run-A" and not paused.is_set():
            seen_temps.append(_hidden(out))
            paused.set()
            assert resume.wait(120)

    if pause_at == "buffers":
        class Accumulator(scene.MemmapAccumulator):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                hold()

        monkeypatch.setattr(scene, "MemmapAccumulator", Accumulator)
    else:
        class Staged(scene.OutputSet):
            def commit(self):
                hold()
                return super().commit()

        monkeypatch.setattr(scene, "OutputSet", Staged)
    codes = {}
    a = threading.Thread(target=lambda: codes.setdefault("A", _in_process(*_batch(work, "a", out))), name="run-A")
    a.start()
    try:
        assert paused.wait(120), "run A never reached its pause"
        codes["B"] = _in_process(*_batch(work, "b", out))
    finally:
        resume.set()
        a.join(120)
    assert seen_temps and seen_temps[0], "run A had no temp file in the folder when B started"
    assert codes == {"A": 0, "B": 0}
    assert _hidden(out) == []
    got, want = _outputs(out), _outputs(work / "ref")
    assert sorted(got) == sorted(want) and all(np.array_equal(got[k], want[k]) for k in want)
    rows = Ledger(out).entries()
    assert sorted(r["item"] for r in rows if r.get("kind") == "scene" and r["status"] == "done") == \
        [f"S{i}_L" for i in range(4)]


def test_a_killed_runs_temp_files_are_still_removed(work, tmp_path):
    """The clean-up the lock guards still runs when nobody works in the folder (a killed run's leftovers)."""
    out = tmp_path / "after_kill"
    out.mkdir()
    for name in (".rsadapt-left-dead.f32", ".S0_L_disp.tif.dead.tmp"):
        (out / name).write_bytes(b"\0" * 64)
    assert _in_process(*_batch(work, "a", out)) == 0
    assert _hidden(out) == []


def _cli(*argv) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "rsadapt", *argv], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_two_predict_processes_into_one_folder_at_once(work, tmp_path):
    out = tmp_path / "procs"
    procs = [_cli(*_batch(work, name, out)) for name in ("a", "b")]
    results = [(p.wait(timeout=300), p.stdout.read(), p.stderr.read()) for p in procs]
    assert [r[0] for r in results] == [0, 0], results
    assert all(r[1] == "" and r[2] == "" for r in results), results  # --quiet: nothing on stdout or stderr
    got, want = _outputs(out), _outputs(work / "ref")
    assert all(np.array_equal(got[k], want[k]) for k in want)
    assert _hidden(out) == []


# -- two publishes into one zoo -----------------------------------------------------------------------------
def test_two_publishes_of_one_tag_into_one_zoo_at_once(work, tmp_path):
    """A plain and a --force publish of one tag at the same time (zoo_publish's lock serialises them): the forced
    one always succeeds, the plain one either comes first (and is replaced) or is refused in one line; the model
    left is complete and verified, and no staging folder is left."""
    zoo_dir = tmp_path / "zoo"
    base = ["zoo", "publish", str(work / "model"), "--zoo", str(zoo_dir), "--tag", "a", "--quiet"]
    procs = {"plain": _cli(*base), "force": _cli(*base, "--force", "--dtype", "float32")}
    results = {k: (p.wait(timeout=300), p.stderr.read()) for k, p in procs.items()}
    assert results["force"][0] == 0, results
    plain_rc, plain_err = results["plain"]
    assert plain_rc == 0 or (plain_rc == 2 and "already published under this tag" in plain_err and
                             plain_err.count("\n") == 1), results
    card = zoo.verify_dir(zoo_dir / "hmsmnet_tiny.a")
    assert card.weights.dtype == "float32"  # the plain one installs only before the forced one, or not at all
    assert sorted(p.name for p in zoo_dir.iterdir()) == [".rsadapt-zoo.lock", "hmsmnet_tiny.a"]
    left, right = _textured(32, 48, 2, seed=7)
    d = rsadapt.predict(f"local-dir:{zoo_dir / 'hmsmnet_tiny.a'}", left, right)
    assert d.shape == (32, 48) and np.isfinite(d).all()


# -- a full disk in the middle of predict -------------------------------------------------------------------
def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.fixture
def scene_dir(work, tmp_path):
    """One scene with the outputs of a first run in place (they must survive a failed second run)."""
    d = tmp_path / "scene"
    d.mkdir()
    for name in ("S1_L.tif", "S1_R.tif"):
        (d / name).write_bytes((work / "scenes" / name).read_bytes())
    assert _in_process(*_single(work, d)) == 0
    for k, name in enumerate(("D.tif", "DR.tif")):  # old outputs that differ from what a rerun writes
        write_disparity_tiff(d / name, np.full((64, 112), 10.0 + k, np.float32))
    tifffile.imwrite(d / "V.tif", np.full((64, 112), 3, np.uint8))
    return d


def _single(work, d: Path) -> list[str]:
    return ["predict", "--model", str(work / "model"), "--left", str(d / "S1_L.tif"), "--right", str(d / "S1_R.tif"),
            "--out", str(d / "D.tif"), "--right-out", str(d / "DR.tif"), "--validity", str(d / "V.tif"),
            "--tile", "64", "--overlap", "32", "--quiet"]


def _files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def _fail_nth(calls: list, n: int, real):
    def fn(*args, **kwargs):
        calls.append(args[0] if args else None)
        if len(calls) == n:
            if isinstance(args[0], (str, os.PathLike)) and real is not None and real.__name__ == "imwrite":
                with open(args[0], "wb") as fh:  # a half-written file, as a disk filling up leaves it
                    fh.write(b"II*\0" + b"\0" * 1000)
            _enospc()
        return real(*args, **kwargs)
    return fn


@pytest.mark.parametrize("where", ["buffers", "first output", "second output", "fsync"])
def test_enospc_during_predict_keeps_the_old_outputs_and_leaves_no_temp_file(work, scene_dir, monkeypatch, capsys,
                                                                             where):

    before = _files(scene_dir)
    assert set(before) == {"S1_L.tif", "S1_R.tif", "D.tif", "DR.tif", "V.tif"}
    calls: list = []
    if where == "buffers":
        monkeypatch.setattr(os, "posix_fallocate", _fail_nth(calls, 2, os.posix_fallocate))  # the 2nd map
    elif where in ("first output", "second output"):
        monkeypatch.setattr(tifffile, "imwrite", _fail_nth(calls, 1 if where == "first output" else 2,
                                                           tifffile.imwrite))
    else:
        real = os.fsync

        def fsync(fd):
            if os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp"):  # a staged output
                calls.append(fd)
                _enospc()
            return real(fd)

        monkeypatch.setattr(os, "fsync", fsync)
    capsys.readouterr()
    rc = _in_process(*_single(work, scene_dir))
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and err.startswith("rsadapt: error:") and "no space left on the device" in err, err
    assert "Traceback" not in err
    assert calls, "the fault was never injected"
    assert _files(scene_dir) == before  # the old outputs byte for byte, and no temp file beside them
    assert _hidden(scene_dir) == []


def test_enospc_in_a_batch_fails_that_scene_only_and_keeps_its_old_outputs(work, tmp_path, monkeypatch, capsys):
    out = tmp_path / "batch"
    assert _in_process(*_batch(work, "a", out)) == 0
    for k, name in enumerate(_outputs(out, (0, 1))):  # old outputs that differ from what a rerun writes
        tifffile.imwrite(out / name, np.full((4, 4), k, np.float32))
    before = {k: (out / k).read_bytes() for k in _outputs(out, (0, 1))}
    calls: list = []
    real = tifffile.imwrite

    def imwrite(path, *args, **kwargs):  # the disk fills up while S0 is written (its second output)
        calls.append(path)
        if len(calls) == 2:
            _enospc()
        return real(path, *args, **kwargs)

    monkeypatch.setattr(tifffile, "imwrite", imwrite)
    (out / "ledger").rename(tmp_path / "old-ledger")  # forget the first run: both scenes are redone
    capsys.readouterr()
    rc = _in_process(*_batch(work, "a", out))
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "scene S0_L" in err and "no space left on the device" in err, err
    after = {k: (out / k).read_bytes() for k in before}
    assert all(after[k] == before[k] for k in before if k.startswith("S0_"))  # S0: old outputs intact
    assert all(np.array_equal(read_disparity(out / k), read_disparity(work / "ref" / k))
               for k in before if k.startswith("S1_") and "validity" not in k)  # S1 redone
    assert _hidden(out) == []
    rows = Ledger(out).latest()
    assert rows["S0_L"]["status"] == "failed" and rows["S1_L"]["status"] == "done"
