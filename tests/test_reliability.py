"""Issue 12 faults that need more than a one-line table entry: NaN / Inf pixels are nodata pixel by pixel
(with a warning), outputs are never half written or lost (unwritable folders, a late failure, a full disk),
plugins cannot exit the process or take over a built-in name, library warnings are one rsadapt line."""
from __future__ import annotations

import errno
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

from rsadapt.cli.main import main
from rsadapt.io import read_disparity, write_disparity_tiff, write_tiff

P = ["predict", "--model", "hmsmnet_lite.synth", "--quiet"]
TINY = ["--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image"]


def _pair(folder: Path, dtype=np.float32, size=(64, 96)):
    rng = np.random.default_rng(1)
    left = (rng.random((*size, 3)) * 200 + 20).astype(dtype)
    right = np.roll(left, 2, axis=1)
    return left, right


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_error(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rsadapt: error:") and "Traceback" not in err, err
    return lines[0]


# -- 1. NaN / Inf pixels -------------------------------------------------------------------------------
def test_nan_and_inf_pixels_are_nodata_pixel_by_pixel(tmp_path, capsys):
    left, right = _pair(tmp_path)
    write_tiff(tmp_path / "L.tif", left)
    write_tiff(tmp_path / "R.tif", right)
    assert main(P + ["--left", str(tmp_path / "L.tif"), "--right", str(tmp_path / "R.tif"),
                     "--out", str(tmp_path / "clean.tif")]) == 0
    bad = left.copy()
    bad[5, 7, 1] = np.nan
    bad[20, 30, :] = np.inf
    bad[40, 50, 2] = -np.inf
    write_tiff(tmp_path / "Lbad.tif", bad)
    capsys.readouterr()
    assert main(P + ["--left", str(tmp_path / "Lbad.tif"), "--right", str(tmp_path / "R.tif"),
                     "--out", str(tmp_path / "bad.tif")]) == 0
    err = capsys.readouterr().err
    assert err.startswith("rsadapt: warning:") and "Lbad.tif" in err and "3 NaN/Inf pixel(s)" in err
    clean, got = read_disparity(tmp_path / "clean.tif"), read_disparity(tmp_path / "bad.tif")
    hole = np.isnan(got)
    assert hole.sum() == 3 and hole[5, 7] and hole[20, 30] and hole[40, 50]
    assert np.isfinite(clean).all()
    # far from the bad pixels the prediction is the clean one (the network never saw a NaN)
    # a bad pixel is treated exactly as a nodata pixel (all bands 0): same prediction everywhere
    zeroed = left.copy()
    zeroed[5, 7], zeroed[20, 30], zeroed[40, 50] = 0, 0, 0
    write_tiff(tmp_path / "Lzero.tif", zeroed)
    assert main(P + ["--left", str(tmp_path / "Lzero.tif"), "--right", str(tmp_path / "R.tif"),
                     "--out", str(tmp_path / "zero.tif")]) == 0
    as_nodata = read_disparity(tmp_path / "zero.tif")
    assert np.array_equal(np.isnan(as_nodata), hole)
    assert np.allclose(got[~hole], as_nodata[~hole], atol=1e-4)


def test_eval_on_a_dataset_with_nan_pixels_gives_finite_metrics_and_a_warning(tmp_path, capsys):
    root = tmp_path / "ds"
    for sub in ("left", "right", "disp"):
        (root / sub).mkdir(parents=True)
    left, right = _pair(tmp_path, size=(64, 64))
    left[3:5, 3:5, 0] = np.nan
    right[10, 10, :] = np.inf
    write_tiff(root / "left" / "a.tif", left)
    write_tiff(root / "right" / "a.tif", right)
    write_disparity_tiff(root / "disp" / "a.tif", np.full((64, 64), 2.0, np.float32))
    out = tmp_path / "r.json"
    assert main(["eval", *TINY, "--dataset", f"folder:{root}", "--json-out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "rsadapt: warning:" in err and "5 NaN/Inf input pixel(s)" in err
    ds = next(iter(json.loads(out.read_text())["datasets"].values()))
    assert ds["epe"] is not None and np.isfinite(ds["epe"])
    assert ds["image_mean"]["pred_valid_frac"] == pytest.approx(1 - 4 / 64 ** 2)


def test_metrics_warns_when_no_ground_truth_pixel_is_valid(tmp_path, capsys):
    write_disparity_tiff(tmp_path / "gt.tif", np.full((8, 8), -999, np.float32), nodata=-999)
    write_disparity_tiff(tmp_path / "pred.tif", np.zeros((8, 8), np.float32))
    assert main(["metrics", "--pred", str(tmp_path / "pred.tif"), "--gt", str(tmp_path / "gt.tif")]) == 0
    err = capsys.readouterr().err
    assert err.startswith("rsadapt: warning:") and "no valid ground-truth pixel" in err and "gt.tif" in err


# -- 3 / 4 / 5. outputs ----------------------------------------------------------------------------------
@pytest.fixture
def scene(tmp_path):
    left, right = _pair(tmp_path, dtype=np.uint8)
    write_tiff(tmp_path / "L.tif", left)
    write_tiff(tmp_path / "R.tif", right)
    write_disparity_tiff(tmp_path / "out" / "D.tif", np.zeros((8, 8), np.float32))  # an earlier result
    (tmp_path / "ro").mkdir()
    return tmp_path


def _read_only(monkeypatch, folder: Path):
    """Creating a file in ``folder`` fails with EACCES, as in a read-only folder (tests run as root, where
    chmod would not stop anything)."""
    real = tempfile.mkstemp

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and Path(dir).resolve() == folder.resolve():
            raise PermissionError(errno.EACCES, "Permission denied", str(folder))
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


def test_predict_into_a_read_only_folder(scene, monkeypatch, capsys):
    _read_only(monkeypatch, scene / "ro")
    before = _files(scene)
    rc = main(P + ["--left", str(scene / "L.tif"), "--right", str(scene / "R.tif"), "--out", str(scene / "ro" / "D.tif")])
    line = _one_error(capsys.readouterr().err)
    assert rc == 2 and "ro/D.tif" in line and "not writable" in line
    assert _files(scene) == before


def test_unwritable_right_out_keeps_the_existing_out(scene, monkeypatch, capsys):
    _read_only(monkeypatch, scene / "ro")
    before = _files(scene)
    rc = main(P + ["--left", str(scene / "L.tif"), "--right", str(scene / "R.tif"), "--out", str(scene / "out" / "D.tif"),
                   "--right-out", str(scene / "ro" / "DR.tif")])
    assert rc == 2 and "--right-out" in _one_error(capsys.readouterr().err)
    assert _files(scene) == before


def test_a_late_failure_of_the_right_view_keeps_the_existing_out(scene, monkeypatch, capsys):
    """The right output fails only while it is written (the disk fills up): the left one was already
    complete in its temp file, but the existing --out is not replaced and no temp file stays."""
    import tifffile

    real = tifffile.imwrite

    def write(path, *args, **kwargs):
        if ".DR.tif." in str(path):  # the temp file of the right view
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(tifffile, "imwrite", write)
    before = _files(scene)
    rc = main(P + ["--left", str(scene / "L.tif"), "--right", str(scene / "R.tif"), "--out", str(scene / "out" / "D.tif"),
                   "--right-out", str(scene / "out" / "DR.tif")])
    line = _one_error(capsys.readouterr().err)
    assert rc == 2 and "DR.tif" in line and "no space left" in line
    assert _files(scene) == before


def test_disk_full_while_reserving_the_buffers(scene, monkeypatch, capsys):
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    before = _files(scene)
    rc = main(P + ["--left", str(scene / "L.tif"), "--right", str(scene / "R.tif"), "--out", str(scene / "out" / "D.tif")])
    line = _one_error(capsys.readouterr().err)
    assert rc == 2 and "no space left" in line and str(scene / "out") in line
    assert _files(scene) == before  # no .rsadapt-*.f32 left behind


def test_disk_full_while_writing_the_tiff(scene, monkeypatch, capsys):
    import tifffile

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tifffile, "imwrite", full)
    before = _files(scene)
    rc = main(P + ["--left", str(scene / "L.tif"), "--right", str(scene / "R.tif"), "--out", str(scene / "out" / "D.tif")])
    line = _one_error(capsys.readouterr().err)
    assert rc == 2 and "no space left" in line and "D.tif" in line
    assert _files(scene) == before


def test_eval_json_into_a_read_only_folder_fails_before_evaluating(scene, monkeypatch, capsys):
    import rsadapt.evaluate as ev

    _read_only(monkeypatch, scene / "ro")
    monkeypatch.setattr(ev, "evaluate", lambda *a, **k: pytest.fail("evaluated before checking --json"))
    rc = main(["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--json-out", str(scene / "ro" / "r.json")])
    assert rc == 2 and "--json" in _one_error(capsys.readouterr().err)


def test_save_pretrained_into_a_read_only_folder_keeps_the_old_model(tmp_path, monkeypatch):
    import torch

    import rsadapt
    from rsadapt.adapter import adapt
    from rsadapt.errors import RsadaptError

    torch.manual_seed(0)
    model = adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    rsadapt.save_pretrained(model, tmp_path / "m")
    before = _files(tmp_path)
    _read_only(monkeypatch, tmp_path / "m")
    with pytest.raises(RsadaptError, match="not writable"):
        rsadapt.save_pretrained(model, tmp_path / "m", tag="new")
    assert _files(tmp_path) == before


def test_batch_with_duplicate_stems_writes_nothing(tmp_path, capsys):
    left, right = _pair(tmp_path, dtype=np.uint8)
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        write_tiff(tmp_path / sub / "scene.tif", left)
        write_tiff(tmp_path / sub / "scene_r.tif", right)
    (tmp_path / "list.txt").write_text("a/scene.tif a/scene_r.tif\nb/scene.tif b/scene_r.tif\n")
    rc = main(P + ["--batch", str(tmp_path / "list.txt"), "--out-dir", str(tmp_path / "out")])
    line = _one_error(capsys.readouterr().err)
    assert rc == 2 and "a/scene.tif" in line and "b/scene.tif" in line
    assert not list((tmp_path / "out").glob("*")) if (tmp_path / "out").exists() else True


# -- 13 / 14. plugins --------------------------------------------------------------------------------------
def _site(tmp_path: Path, module: str, entry: str, source: str) -> Path:
    from plugin_site import plugin_site

    return plugin_site(tmp_path, module, entry, source)


@pytest.fixture
def fresh_host(monkeypatch):
    from rsadapt import plugins

    monkeypatch.delenv("RSADAPT_STRICT_PLUGINS", raising=False)
    monkeypatch.setattr(plugins, "_host", None)
    yield
    plugins._host = None


def test_plugin_raising_systemexit_on_import_is_a_failed_plugin(tmp_path, monkeypatch, capsys, fresh_host):
    monkeypatch.syspath_prepend(str(_site(tmp_path, "exiter", "exiter", "import sys\nsys.exit(3)\n")))
    assert main(["models"]) == 0
    out, err = capsys.readouterr()
    assert "hmsmnet_lite" in out and "cfnet" in out
    assert err.splitlines() == ["rsadapt: warning: rsadapt plugin 'exiter' (exiter) import failed: SystemExit: 3"]


def test_third_party_plugin_cannot_take_a_builtin_name(tmp_path, monkeypatch, capsys, fresh_host):
    source = ("from rsadapt import hookimpl\n\n@hookimpl\ndef rsadapt_register_models(registry):\n"
              "    registry.register('aaa_extra', 'aaa_dup:f')\n"
              "    registry.register('hmsmnet_lite', 'aaa_dup:f')\n")
    monkeypatch.syspath_prepend(str(_site(tmp_path, "aaa_dup", "aaa", source)))
    assert main(["plugins", "--json"]) == 0
    infos = {p["name"]: p for p in json.loads(capsys.readouterr().out)}
    assert infos["hmsmnet"]["status"] == "loaded"
    assert infos["aaa"]["status"] == "failed" and "'hmsmnet'" in infos["aaa"]["error"] and "'aaa'" in infos["aaa"]["error"]
    from rsadapt.plugins import get_host

    host = get_host()
    assert host.models.get("hmsmnet_lite").plugin == "hmsmnet" and "aaa_extra" not in host.models
    left = np.zeros((1, 3, 32, 32), np.float32)
    import torch

    model = __import__("rsadapt").create_model("hmsmnet_lite.synth", pretrained=True)
    assert model(torch.from_numpy(left), torch.from_numpy(left)).disparity.shape[-2:] == (32, 32)


# -- smaller: warnings as rsadapt lines --------------------------------------------------------------------
def test_missing_zoo_path_entry_is_warned_about(tmp_path, monkeypatch, capsys):
    from rsadapt import zoo

    monkeypatch.setenv("RSADAPT_ZOO_PATH", str(tmp_path / "no-zoo"))
    monkeypatch.setattr(zoo, "_warned_missing", set())
    assert main(["zoo", "list"]) == 0
    err = capsys.readouterr().err
    assert err.splitlines() == [f"rsadapt: warning: $RSADAPT_ZOO_PATH entry {tmp_path / 'no-zoo'} does not exist; "
                                f"it is skipped"]


def test_library_warnings_print_as_one_rsadapt_line(capsys):
    import warnings

    from rsadapt.cli import main as cli

    cli._show_warning(UserWarning("torch says\n  something   long"), UserWarning, "x.py", 1)
    assert capsys.readouterr().err == "rsadapt: warning: torch says something long\n"
    with warnings.catch_warnings():
        cli._route_library_warnings()
        import logging

        logging.getLogger("tifffile").warning("odd tag\nvalue")
    assert capsys.readouterr().err == "rsadapt: warning: tifffile: odd tag value\n"
