"""`rsadapt train --resume`: a CPU run killed mid-epoch and resumed ends bit-identical to an
uninterrupted one (weights, optimiser, logs), including with augmentation (crop, flip, jitter)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import test_train_support as S
from test_train_support import standin_plugin  # noqa: F401  (module fixture)
from rsadapt.train import run_training
from rsadapt.train.checkpoint import checkpoint_paths, list_checkpoints

pytestmark = pytest.mark.usefixtures("standin_plugin")
SUPPORT = Path(S.__file__)

CONFIG = S.base_config(epochs=2, steps_per_epoch=4, data__flip=True, data__jitter=True,
                       early_stop={"criterion": "none", "every_steps": 2}, checkpoint={"every_steps": 3, "keep_last": 5})


def _run_cli_killed(config_path: Path, run_dir: Path, kill_at: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()), PYTHONPATH=os.pathsep.join([str(SUPPORT.parent), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, str(SUPPORT.parent / "kill_driver.py"), str(kill_at), str(SUPPORT), "train",
                           "--config", str(config_path), "--out", str(run_dir), "--quiet"], env=env,
                          capture_output=True, text=True, timeout=120)


def test_killed_run_resumes_bit_identical(tmp_path):
    reference = run_training(CONFIG, tmp_path / "reference", quiet=True)
    config_path = tmp_path / "config.json"
    config_path.write_text(json.dumps(CONFIG))
    run_dir = tmp_path / "killed"
    proc = _run_cli_killed(config_path, run_dir, kill_at=5)  # step 5 = 2nd batch of epoch 2
    assert proc.returncode == 17, proc.stderr
    assert list_checkpoints(run_dir) == [3, 5] and not (run_dir / "final").exists()
    # lose the newest checkpoint too: the evaluation logged at step 4 must be redone, not duplicated
    for p in checkpoint_paths(run_dir, 5):
        p.unlink()
    assert [r["step"] for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines())] == [0, 2, 4]

    from rsadapt.cli.main import main

    assert main(["train", "--out", str(run_dir), "--resume", "--quiet"]) == 0  # config read from RUN_DIR

    ref_last = load_file(checkpoint_paths(reference.run_dir, 8)[0])
    got_last = load_file(checkpoint_paths(run_dir, 8)[0])
    assert ref_last.keys() == got_last.keys()
    for key in ref_last:  # weights, Adam moments and the RNG state
        assert torch.equal(ref_last[key], got_last[key]), key
    ref_final = load_file(reference.run_dir / "final" / "model.safetensors")
    got_final = load_file(run_dir / "final" / "model.safetensors")
    assert ref_final.keys() == got_final.keys() and all(torch.equal(ref_final[k], got_final[k]) for k in ref_final)
    assert (run_dir / "metrics.jsonl").read_text() == (reference.run_dir / "metrics.jsonl").read_text()
    ref_state = json.loads(checkpoint_paths(reference.run_dir, 8)[1].read_text())
    got_state = json.loads(checkpoint_paths(run_dir, 8)[1].read_text())
    assert got_state["rng"] == ref_state["rng"] and got_state["optimizer"] == ref_state["optimizer"]


def test_augmentation_really_varies_and_is_seeded(tmp_path):
    """The bit-identity above is not vacuous: crops/flips/jitter differ between positions, and a
    different seed gives different weights."""
    from rsadapt.train.data import EpochOrder, SeededSamples, train_transform_factory

    samples = SeededSamples(S.StandinDataset(8, 32, 1), train_transform_factory([24, 24], flip=True, jitter=True))
    order = EpochOrder(8, seed=3, global_batch=2, steps_per_epoch=4)
    first = [samples[item]["left"] for batch in order.batches(0) for item in batch]
    again = [samples[item]["left"] for batch in order.batches(0) for item in batch]
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    assert sorted(i for batch in order.batches(0) for i, _ in batch) == list(range(8))  # a permutation
    other_epoch = [i for batch in order.batches(1) for i, _ in batch]
    assert other_epoch != [i for batch in order.batches(0) for i, _ in batch]
    resumed = [samples[item]["left"] for batch in order.batches(0, start_step=2) for item in batch]
    assert all(torch.equal(a, b) for a, b in zip(first[4:], resumed))
    a = run_training(S.base_config(epochs=1), tmp_path / "a", quiet=True)
    b = run_training(S.base_config(epochs=1, seed=4), tmp_path / "b", quiet=True)
    wa = load_file(a.final_dir / "model.safetensors")
    wb = load_file(b.final_dir / "model.safetensors")
    assert any(not torch.equal(wa[k], wb[k]) for k in wa)
