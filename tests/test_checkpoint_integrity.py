"""Checkpoints carry checksums: a truncated or bit-flipped one is refused on resume with one line naming the
file (and the older step to fall back to); an old checkpoint without checksums still resumes, with a warning;
resuming stays bit-exact. Configs: NaN / Infinity never pass validation; a broken saved config is a clean error."""
import json

import pytest
import torch
from safetensors.torch import load_file

import test_train_support as S
from test_train_support import standin_plugin  # noqa: F401  (module fixture)
from rsadapt.cli.main import main
from rsadapt.errors import RsadaptError
from rsadapt.train import run_training
from rsadapt.train.checkpoint import checkpoint_paths, list_checkpoints
from rsadapt.train.config import resolve_config

pytestmark = pytest.mark.usefixtures("standin_plugin")

CONFIG = S.base_config(epochs=1, steps_per_epoch=4, early_stop={"criterion": "none", "eval_at_start": False},
                       checkpoint={"every_steps": 2, "keep_last": 5})


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A run of 4 steps with checkpoints at steps 2 and 4 (written by this rsadapt, with checksums)."""
    run = tmp_path_factory.mktemp("ckpt") / "run"
    run_training(CONFIG, run, quiet=True)
    assert list_checkpoints(run) == [2, 4]
    return run


def _copy_run(src, dst, steps=(2,)):
    """The run's config and the given checkpoints only: resuming continues from the newest of them."""
    (dst / "checkpoints").mkdir(parents=True)
    (dst / "config.json").write_bytes((src / "config.json").read_bytes())
    for step in steps:
        for p in checkpoint_paths(src, step):
            (dst / "checkpoints" / p.name).write_bytes(p.read_bytes())
    return dst


def _resume(run, capsys):
    rc = main(["train", "--out", str(run), "--resume", "--quiet"])
    return rc, capsys.readouterr().err


def test_checkpoint_json_records_sizes_and_checksums(finished_run):
    weights, js = checkpoint_paths(finished_run, 4)
    info = json.loads(js.read_text())
    assert info["tensors_size"] == weights.stat().st_size
    assert len(info["tensors_sha256"]) == 64 and len(info["json_sha256"]) == 64


@pytest.mark.parametrize("damage", ["truncate", "bitflip", "json_edit"])
def test_damaged_checkpoint_is_refused_naming_the_file(finished_run, tmp_path, capsys, damage):
    run = _copy_run(finished_run, tmp_path / "run", steps=(2,))
    weights, js = checkpoint_paths(run, 2)
    if damage == "truncate":
        weights.write_bytes(weights.read_bytes()[:-100])
    elif damage == "bitflip":
        data = bytearray(weights.read_bytes())
        data[len(data) // 2] ^= 0x10  # inside the tensor data: the header still parses
        weights.write_bytes(bytes(data))
    else:
        info = json.loads(js.read_text())
        info["step_in_epoch"] += 1
        js.write_text(json.dumps(info))
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()}
    rc, err = _resume(run, capsys)
    assert rc == 2 and err.startswith("rsadapt: error:") and err.count("\n") == 1 and "Traceback" not in err
    assert "damaged checkpoint" in err and "step_00000002" in err
    # nothing was written over the damaged checkpoint and no new one appeared
    assert {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()} == before


def test_damaged_newest_checkpoint_names_the_older_one(finished_run, tmp_path, capsys):
    run = _copy_run(finished_run, tmp_path / "run", steps=(2, 4))
    weights, _ = checkpoint_paths(run, 4)
    weights.write_bytes(weights.read_bytes()[:-8])
    rc, err = _resume(run, capsys)
    assert rc == 2 and "step_00000004" in err and "resume from step 2" in err


def test_old_checkpoint_without_checksums_resumes_bit_exact_with_a_warning(finished_run, tmp_path, capsys):
    run = _copy_run(finished_run, tmp_path / "run", steps=(2,))
    _, js = checkpoint_paths(run, 2)
    info = json.loads(js.read_text())
    for key in ("tensors_size", "tensors_sha256", "json_sha256"):
        del info[key]  # as written before checksums existed
    js.write_text(json.dumps(info, allow_nan=True) + "\n")
    rc, err = _resume(run, capsys)
    assert rc == 0, err
    assert "rsadapt: warning:" in err and "without checksums" in err
    ref, got = load_file(checkpoint_paths(finished_run, 4)[0]), load_file(checkpoint_paths(run, 4)[0])
    assert ref.keys() == got.keys() and all(torch.equal(ref[k], got[k]) for k in ref)


def test_stale_temp_files_of_a_killed_run_are_removed(finished_run, tmp_path, capsys):
    run = _copy_run(finished_run, tmp_path / "run", steps=(2,))
    stale = run / "checkpoints" / ".step_00000004.safetensors.abc123.tmp"
    stale.write_bytes(b"half a checkpoint")
    rc, err = _resume(run, capsys)
    assert rc == 0, err
    assert not stale.exists() and list_checkpoints(run)[-1] == 4


@pytest.mark.parametrize("override,key", [("optim.lr=NaN", "optim.lr"), ("optim.lr=Infinity", "optim.lr"),
                                          ("early_stop.min_delta=-Infinity", "early_stop.min_delta"),
                                          ("loss.smooth_weight=NaN", "loss.smooth_weight"),
                                          ("optim.grad_clip=1e999", "optim.grad_clip")])
def test_non_finite_config_values_are_refused(override, key):
    with pytest.raises(RsadaptError, match=rf"config: {key.replace('.', '[.]')} must be a finite number"):
        resolve_config(CONFIG, [override])


def test_print_config_refuses_nan(tmp_path, capsys):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(CONFIG)[:-1] + ', "seed": 1}')
    path.write_text(path.read_text().replace('"lr": 0.01', '"lr": NaN'))
    assert main(["train", "--config", str(path), "--print-config"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == "rsadapt: error: config: optim.lr must be a finite number, got NaN\n"


@pytest.mark.parametrize("content", [b'{"model": ', b"\xff\xfe\x00garbage", b'{"model": {"arch": "standin_tiny"}, '
                                     b'"data": {"train": "standin:8"}, "seed": NaN}'])
def test_resume_with_a_broken_saved_config(finished_run, tmp_path, capsys, content):
    run = _copy_run(finished_run, tmp_path / "run", steps=(2,))
    (run / "config.json").write_bytes(content)
    rc, err = _resume(run, capsys)
    assert rc == 2 and err.startswith("rsadapt: error:") and err.count("\n") == 1
    assert str(run / "config.json") in err
    assert (run / "config.json").read_bytes() == content


def test_a_new_run_that_fails_before_its_first_checkpoint_leaves_nothing(tmp_path, capsys):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({**CONFIG, "data": {**CONFIG["data"], "train": f"us3d:{tmp_path / 'no-data'}"}}))
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert "no-data" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # no stray config.json: the same command can simply be rerun
    (tmp_path / "existing").mkdir()
    (tmp_path / "existing" / "notes.txt").write_text("mine\n")
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "existing"), "--quiet"]) == 2
    assert sorted(p.name for p in (tmp_path / "existing").iterdir()) == ["notes.txt"]
