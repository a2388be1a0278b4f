"""A full disk (ENOSPC) under export, train and zoo publish (issue 24): each ends in one
``rsadapt: error:`` line and exit 2, every output that existed before is byte-identical and no temp file is
left. The disk is full in two ways: the low-level write of rsadapt's atomic writers mocked to raise
ENOSPC (everywhere), and a real, small tmpfs (where this process may mount one: root with
CAP_SYS_ADMIN; skipped elsewhere) — the only way to meet TorchScript's own C++ writer, which aborted
the process (SIGABRT, exit 134) on a full disk and so runs in a subprocess here."""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest

from rsadapt.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image"]
OLD = b"previous export\n"


# -- helpers shared with tests/test_bad_inputs_export.py ------------------------------------------------
def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> bytes), hidden temp files included."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def run_cli(argv, capfd) -> tuple[int, str, str]:
    """The CLI in-process; (exit code, stdout, stderr) as the file descriptors saw them."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    out, err = capfd.readouterr()
    return rc, out, err


def assert_one_error(rc, err: str, *fragments: str) -> str:
    lines = err.splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("rsadapt: error:"), err
    assert "Traceback" not in err and all(f in lines[0] for f in fragments), (fragments, err)
    return lines[0]


@contextlib.contextmanager
def tmpfs(path: Path, size: str, *, readonly_after=None):
    """A ``size`` tmpfs mounted on ``path`` for the block (unmounted after); ``readonly_after(path)``, when
    given, fills it first, then it is remounted read-only (EROFS: even root cannot write there). Skips the
    test where no tmpfs can be mounted (not root, no CAP_SYS_ADMIN, no mount(8))."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or not shutil.which("mount") or not sys.platform.startswith("linux"):
        pytest.skip("mounting a small tmpfs needs root on Linux")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(path)],
                          capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        if readonly_after is not None:
            readonly_after(path)
            subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True, capture_output=True)
        yield path
    finally:
        if subprocess.run(["umount", str(path)], capture_output=True).returncode:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(folder: Path) -> None:
    """Fill the device of ``folder`` to the last byte (a filler file written until ENOSPC)."""
    with open(folder / "filler", "wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    assert shutil.disk_usage(folder).free < 4096


def _path_of(fd: int) -> str:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return ""


@pytest.fixture
def no_space(monkeypatch):
    """ENOSPC from the low-level write of rsadapt's writers (their fsync) for files whose name matches
    ``no_space.match`` (all by default; names are read from /proc/self/fd); ``no_space.hits`` counts the
    refused writes and ``no_space.first``, when set, is called at the first one (to snapshot the state then)."""
    real_fsync = os.fsync
    state = types.SimpleNamespace(match=lambda name: True, hits=0, first=None)

    def fsync(fd):
        name = _path_of(fd) if isinstance(fd, int) else ""
        if state.match(os.path.basename(name)):
            if state.hits == 0 and state.first is not None:
                state.first()
            state.hits += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return state


# -- export ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt, name", [("torchscript", "model.pt"), ("onnx", "model.onnx")])
def test_export_onto_a_full_disk_keeps_the_old_file_and_leaves_no_temp(tmp_path, capfd, no_space, fmt, name):
    if fmt == "onnx":
        pytest.importorskip("onnxscript")
    out = tmp_path / name
    out.write_bytes(OLD)
    before = snapshot(tmp_path)
    rc, stdout, err = run_cli(["export", *TINY, "--size", "32", "32", "--static", "--no-check", "--format", fmt,
                               "--out", out], capfd)
    assert_one_error(rc, err, str(out), "no space left on the device")
    assert no_space.hits == 1 and stdout == ""
    assert snapshot(tmp_path) == before


def test_export_checks_the_free_space_before_writing(tmp_path, capfd, monkeypatch, no_space):
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage._replace(free=200 * 1024))
    out = tmp_path / "model.pt"
    out.write_bytes(OLD)
    before = snapshot(tmp_path)
    rc, _, err = run_cli(["export", *TINY, "--size", "32", "32", "--format", "torchscript", "--out", out], capfd)
    line = assert_one_error(rc, err, str(out), "only 0.2 MiB is free")
    size = float(line.split("it takes ")[1].split(" MiB")[0])
    assert 0.5 < size < 5  # the archive of hmsmnet_tiny (~0.9 MiB): measured, not guessed
    assert no_space.hits == 0  # refused before any write was tried
    assert snapshot(tmp_path) == before


_EXPORT_IN_CHILD = """
import shutil, sys
from rsadapt.cli.main import main
if sys.argv[1] == "lie":  # the free-space check is told there is room: the write meets the full disk
    real = shutil.disk_usage
    shutil.disk_usage = lambda p: real(p)._replace(free=1 << 40)
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("free_space", ["true", "lie"])
def test_torchscript_export_onto_a_real_full_tmpfs_is_an_error_not_an_abort(tmp_path, free_space):
    """Before issue 24 torch's C++ writer aborted the process (exit 134) and left a .tmp behind."""
    with tmpfs(tmp_path / "disk", "256k") as disk:
        out = disk / "model.pt"
        out.write_bytes(OLD)
        fill(disk)
        before = snapshot(disk)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run([sys.executable, "-c", _EXPORT_IN_CHILD, free_space, "export", *TINY, "--size", "32",
                               "32", "--format", "torchscript", "--out", str(out)],
                              capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
        fragment = "is free on its device" if free_space == "true" else "no space left on the device"
        assert_one_error(proc.returncode, proc.stderr, str(out), fragment)
        assert snapshot(disk) == before


# -- train ----------------------------------------------------------------------------------------------
@pytest.fixture
def standin():
    import test_train_support as S

    S.register()
    yield S
    S.unregister()


def test_train_onto_a_full_disk_keeps_the_last_checkpoint_and_resumes(tmp_path, capfd, no_space, standin):
    """The disk fills when the second checkpoint is written: the run stops with one error line, what was
    on disk at that moment is intact (no temp file), and once there is room again ``--resume`` finishes
    the run from the first checkpoint exactly as an undisturbed run does."""
    from rsadapt.train.checkpoint import list_checkpoints

    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("the fault is aimed at one file by its name in /proc/self/fd")
    cfg = standin.base_config(epochs=2, early_stop={"criterion": "none"})  # 8 samples, batch 2: steps 4 and 8
    config = tmp_path / "config.json"
    config.write_text(json.dumps(cfg))
    run = tmp_path / "run"
    at_failure = {}
    no_space.match = lambda name: name.startswith(".step_00000008.")
    no_space.first = lambda: at_failure.update(
        {k: v for k, v in snapshot(tmp_path).items() if not k.endswith(".tmp")})
    rc, _, err = run_cli(["train", "--config", config, "--out", run, "--quiet"], capfd)
    assert_one_error(rc, err, "step_00000008.safetensors", "no space left on the device")
    assert no_space.hits == 1 and list_checkpoints(run) == [4]
    assert snapshot(tmp_path) == at_failure  # nothing lost, no temp file
    no_space.match = lambda name: False  # room again
    rc, _, err = run_cli(["train", "--config", config, "--out", run, "--resume", "--quiet"], capfd)
    assert rc == 0, err
    ref = tmp_path / "ref"
    assert run_cli(["train", "--config", config, "--out", ref, "--quiet"], capfd)[0] == 0
    assert list_checkpoints(run) == list_checkpoints(ref) == [4, 8]
    for name in ("final/model.safetensors", "checkpoints/step_00000008.safetensors", "metrics.jsonl"):
        assert (run / name).read_bytes() == (ref / name).read_bytes(), name


# -- zoo publish ----------------------------------------------------------------------------------------
@pytest.fixture
def trained_dir(tmp_path):
    import rsadapt
    import torch

    torch.manual_seed(0)
    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16)), disp_range=(-16, 16),
                          normalization="image")
    return rsadapt.save_pretrained(model, tmp_path / "run" / "final")


def test_publish_over_a_model_onto_a_full_disk_keeps_the_published_one(trained_dir, tmp_path, capfd, no_space):
    zoo_dir = tmp_path / "zoo"
    no_space.match = lambda name: False
    assert run_cli(["zoo", "publish", trained_dir, "--tag", "unit", "--zoo", zoo_dir, "--quiet"], capfd)[0] == 0
    before = snapshot(zoo_dir)
    no_space.match = lambda name: True
    rc, stdout, err = run_cli(["zoo", "publish", trained_dir, "--tag", "unit", "--zoo", zoo_dir, "--force",
                               "--dtype", "float32", "--quiet"], capfd)
    assert_one_error(rc, err, str(zoo_dir / "hmsmnet_tiny.unit"), "no space left on the device")
    assert no_space.hits == 1 and stdout == ""
    assert snapshot(zoo_dir) == before and sorted(os.listdir(zoo_dir)) == [".rsadapt-zoo.lock", "hmsmnet_tiny.unit"]


def test_publish_onto_a_real_full_tmpfs_keeps_the_published_one(trained_dir, tmp_path, capfd):
    from rsadapt import zoo

    with tmpfs(tmp_path / "zoo", "1m") as zoo_dir:
        assert run_cli(["zoo", "publish", trained_dir, "--tag", "unit", "--zoo", zoo_dir, "--quiet"], capfd)[0] == 0
        fill(zoo_dir)
        before = snapshot(zoo_dir)
        rc, _, err = run_cli(["zoo", "publish", trained_dir, "--tag", "unit", "--zoo", zoo_dir, "--force",
                              "--quiet"], capfd)
        assert_one_error(rc, err, str(zoo_dir / "hmsmnet_tiny.unit"), "no space left on the device")
        assert snapshot(zoo_dir) == before
        zoo.verify_dir(zoo_dir / "hmsmnet_tiny.unit")
