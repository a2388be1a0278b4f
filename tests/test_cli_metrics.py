"""``rsadapt metrics``: output, JSON, exit codes and one-line errors (in-process, one real subprocess)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rsadapt.cli.main import main
from rsadapt.io import read_disparity, write_disparity_tiff, write_pfm
from rsadapt.metrics import compute_metrics

ROOT = Path(__file__).resolve().parents[1]
US3D_TILE = ROOT / ".." / "shared" / "data" / "us3d-jax" / "disp" / "JAX_072_011_022_LEFT_DSP.tif"


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.uniform(-20, 20, (16, 24)).astype(np.float32)
    gt[:3] = -999
    pred = gt + rng.normal(0, 2.5, gt.shape).astype(np.float32)
    pred[:3] = 0
    write_disparity_tiff(tmp_path / "gt.tif", gt, nodata=-999)
    write_pfm(tmp_path / "pred.pfm", pred)
    return tmp_path / "pred.pfm", tmp_path / "gt.tif", pred, gt


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rsadapt: error: ") and "Traceback" not in err
    return err


def test_json_equals_compute_metrics(pair, capsys):
    pred_path, gt_path, pred, gt = pair
    assert main(["metrics", "--pred", str(pred_path), "--gt", str(gt_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    ref = compute_metrics(pred, gt, nodata=-999)
    assert ref["n_pixels"] == 13 * 24  # the GDAL_NODATA tag of gt.tif was used by default
    assert doc["metrics"] == pytest.approx(ref)
    assert doc["gt"] == str(gt_path)


def test_human_output_and_range(pair, capsys):
    pred_path, gt_path, pred, gt = pair
    args = ["metrics", "--pred", str(pred_path), "--gt", str(gt_path), "--nodata", "-999", "--disp-range", "-5", "10"]
    assert main(args) == 0
    lines = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
    ref = compute_metrics(pred, gt, nodata=-999, disp_range=(-5, 10))
    assert 0 < ref["n_pixels"] < 13 * 24
    assert float(lines["epe"]) == pytest.approx(ref["epe"], abs=5e-4)
    assert float(lines["d1"].rstrip("%")) == pytest.approx(100 * ref["d1"], abs=5e-3)
    assert int(lines["n_pixels"]) == ref["n_pixels"]


def test_nan_nodata_word(pair, capsys):
    pred_path, gt_path, *_ = pair
    # With nodata NaN the −999 sentinel is evaluated as a disparity (tag ignored): 3 more rows.
    assert main(["metrics", "--pred", str(pred_path), "--gt", str(gt_path), "--nodata", "nan", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["metrics"]["n_pixels"] == 16 * 24


def test_bad_nodata(pair, capsys):
    pred_path, gt_path, *_ = pair
    assert main(["metrics", "--pred", str(pred_path), "--gt", str(gt_path), "--nodata", "abc"]) == 2
    assert "'abc'" in _one_line_error(capsys)


def test_missing_file(pair, tmp_path, capsys):
    _, gt_path, *_ = pair
    missing = tmp_path / "nope.tif"
    assert main(["metrics", "--pred", str(missing), "--gt", str(gt_path)]) == 2
    assert str(missing) in _one_line_error(capsys)


def test_size_mismatch(pair, tmp_path, capsys):
    _, gt_path, *_ = pair
    small = tmp_path / "small.tif"
    write_disparity_tiff(small, np.zeros((8, 8)))
    assert main(["metrics", "--pred", str(small), "--gt", str(gt_path)]) == 2
    err = _one_line_error(capsys)
    assert str(small) in err and str(gt_path) in err and "8x8" in err and "16x24" in err


def test_zero_prediction_on_us3d_tile(tmp_path, capsys):
    if not US3D_TILE.is_file():
        pytest.skip(f"shared US3D tile not found at {US3D_TILE}")
    zeros = tmp_path / "zeros.tif"
    write_disparity_tiff(zeros, np.zeros((1024, 1024), np.float32))
    assert main(["metrics", "--pred", str(zeros), "--gt", str(US3D_TILE), "--nodata", "-999"]) == 0
    out = capsys.readouterr().out
    epe = float(next(line.split()[1] for line in out.splitlines() if line.startswith("epe ")))
    assert epe == pytest.approx(2.34, abs=0.01)
    gt = read_disparity(US3D_TILE, nodata=-999)
    assert epe == pytest.approx(np.nanmean(np.abs(gt.astype(np.float64))), abs=5e-4)


def test_python_m_rsadapt_exit_code(pair, tmp_path):
    _, gt_path, *_ = pair
    missing = tmp_path / "missing.pfm"
    proc = subprocess.run([sys.executable, "-m", "rsadapt", "metrics", "--pred", str(missing), "--gt", str(gt_path)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"rsadapt: error: file not found: {missing}"]


def test_undeclared_sentinel_nodata_is_warned_about(tmp_path, capsys):
    import numpy as np

    from rsadapt.cli.main import main
    from rsadapt.io import write_disparity_tiff

    gt = np.array([[1.0, -999.0], [0.0, -2.0]], np.float32)
    import tifffile

    tifffile.imwrite(tmp_path / "gt.tif", gt)  # no GDAL_NODATA tag, as in the US3D release
    write_disparity_tiff(tmp_path / "pred.tif", np.zeros_like(gt))
    assert main(["metrics", "--pred", str(tmp_path / "pred.tif"), "--gt", str(tmp_path / "gt.tif")]) == 0
    err = capsys.readouterr().err
    assert "1 pixels equal to -999" in err and "--nodata -999" in err
    assert main(["metrics", "--pred", str(tmp_path / "pred.tif"), "--gt", str(tmp_path / "gt.tif"),
                 "--nodata", "-999"]) == 0
    assert "warning" not in capsys.readouterr().err
