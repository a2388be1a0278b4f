"""Data-parallel training under torchrun (2 CPU processes, gloo) equals a single-process run with the
same global batch.

Why equality holds here: rank r takes every 2nd position of the epoch's sequence, so the two ranks'
batches together are the single process's batch, with the same augmentation seeds; the stand-in
network has no BatchNorm (per-rank batch statistics would differ from the global batch's — use
SyncBatchNorm or eval-mode BN for that) and the loss is a mean over equally many pixels per sample
(supervised, every stand-in pixel valid and in range), so DDP's mean of per-rank gradients is the
gradient of the global-batch mean. A loss averaging over a data-dependent mask of the whole batch (the
unsupervised losses' visible pixels, sparse LiDAR ground truth) differs slightly between the two: the
mean of per-rank means is not the mean over the union when the ranks' pixel counts differ.
"""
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
from rsadapt.train.logs import read_metrics

pytestmark = pytest.mark.usefixtures("standin_plugin")
SUPPORT = Path(S.__file__)


@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                    reason="torch.distributed with gloo is not available in this torch build")
def test_two_process_gloo_run_matches_single_process(tmp_path):
    config = S.base_config(manner="supervised", loss={}, epochs=2, data__batch_size=4, data__jitter=True,
                           early_stop={"criterion": "none"})
    single = run_training(config, tmp_path / "single", quiet=True)

    config_path = tmp_path / "config.json"
    config_path.write_text(json.dumps(config))
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(SUPPORT.parent), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           str(SUPPORT), "train", "--config", str(config_path), "--out", str(tmp_path / "ddp"),
                           "--set", "data.batch_size=2", "--quiet"],
                          env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]

    ref = load_file(single.final_dir / "model.safetensors")
    got = load_file(tmp_path / "ddp" / "final" / "model.safetensors")
    assert ref.keys() == got.keys()
    initial = load_file(tmp_path / "ddp" / "checkpoints" / "step_00000002.safetensors")
    assert any(not torch.allclose(initial[f"model.network.{k}"], ref[k], atol=1e-3) for k in ref)  # it trained
    for key in ref:
        torch.testing.assert_close(got[key], ref[key], rtol=1e-4, atol=1e-5)
    rows_single, rows_ddp = read_metrics(single.run_dir), read_metrics(tmp_path / "ddp")
    assert [r["step"] for r in rows_ddp] == [r["step"] for r in rows_single] == [0, 2, 4]  # 8 samples / global batch 4
    for a, b in zip(rows_single, rows_ddp):  # losses and metrics reduced across the two ranks
        for key in ("loss", "ce", "val_loss", "epe", "d1"):
            assert (a[key] is None and b[key] is None) or b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), key
    # only rank 0 wrote: one config, one set of checkpoints, one final dir
    assert json.loads((tmp_path / "ddp" / "config.json").read_text())["data"]["batch_size"] == 2
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == sorted(p.name for p in single.run_dir.iterdir())
