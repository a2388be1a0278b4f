"""Issue 24, items 1, 2 and 16: nodata (declared, NaN, all-zero) enters no statistic; `adapt` treats NaN
as nodata (one warning) and can be resumed or retried; its errors and the checkpoint ones say what is
wrong in one complete line.

Controls: a declared-nodata (or NaN) pixel must be treated exactly as a fill pixel (every band 0), the
value every statistic already leaves out, so the map of the image whose patch holds zeros is the
reference — bit for bit — and, outside a margin around the patch, the map of the clean image is close."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt import zoo
from rsadapt.cli.main import main
from rsadapt.data.synth import generate_pair
from rsadapt.errors import RsadaptError
from rsadapt.io import read_disparity, read_image, write_disparity_tiff, write_tiff

PATCH = 28  # the 28×28 corner
NODATA = 65535
ZOO = "hmsmnet_lite.synth"


# -- helpers (the bad-input table's contract: exit 2, one error line, nothing changed, no temp file) ------
def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse errors
        return int(exc.code)


def _assert_bad_input(argv: list[str], folder: Path, capsys, fragment: str) -> str:
    capsys.readouterr()
    before = _snapshot(folder)
    rc = _run(argv)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("rsadapt: error:") and "Traceback" not in err, err
    assert fragment in lines[0], lines[0]
    assert _snapshot(folder) == before  # nothing existing modified, nothing (no temp file) added
    return lines[0]


def _uint16_pair(size: int = 128, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """An 11-bit-like uint16 pair (the synthetic 8-bit pair scaled by 8)."""
    pair = generate_pair("us-suburban", "wv3", size=size, seed=seed)
    return pair.left.astype(np.uint16) * 8, pair.right.astype(np.uint16) * 8


# -- item 1: declared nodata in predict ------------------------------------------------------------------
@pytest.fixture(scope="module")
def nodata_scene(tmp_path_factory):
    """The clean pair, the left view with a 28×28 corner of 65535 declared as GDAL_NODATA, the same
    file without the tag, and the zero-fill control (the corner all 0)."""
    w = tmp_path_factory.mktemp("nodata_scene")
    left, right = _uint16_pair()
    patched = left.copy()
    patched[:PATCH, :PATCH] = NODATA
    zeroed = left.copy()
    zeroed[:PATCH, :PATCH] = 0
    write_tiff(w / "L.tif", left)
    write_tiff(w / "R.tif", right)
    write_tiff(w / "L_nodata.tif", patched, nodata=NODATA)
    write_tiff(w / "L_undeclared.tif", patched)
    write_tiff(w / "L_zero.tif", zeroed)
    return w


def _predict(w: Path, left: str, extra: list[str]) -> np.ndarray:
    out = w / f"d_{left}_{'_'.join(extra) or 'whole'}.tif"
    assert main(["predict", "--model", ZOO, "--quiet", "--left", str(w / f"{left}.tif"), "--right", str(w / "R.tif"),
                 "--out", str(out), *extra]) == 0
    return read_disparity(out)


@pytest.mark.parametrize("extra", [[], ["--tile", "64", "--overlap", "32"]], ids=["whole", "tiled"])
def test_declared_nodata_stays_out_of_the_image_normalisation(nodata_scene, capsys, extra):
    w = nodata_scene
    got = _predict(w, "L_nodata", extra)
    assert capsys.readouterr().err == ""
    patch = np.zeros(got.shape, bool)
    patch[:PATCH, :PATCH] = True
    np.testing.assert_array_equal(np.isnan(got), patch)  # the declared pixels, and only them, are −999
    # declared nodata is treated exactly as fill pixels: the zero-fill control's map, bit for bit
    control = _predict(w, "L_zero", extra)
    np.testing.assert_array_equal(got, control)
    # and, away from the patch, the map of the clean image (before the fix: ~22 px off on average,
    # the map of the undeclared file, as if 65535 were image content)
    clean = _predict(w, "L", extra)
    undeclared = _predict(w, "L_undeclared", extra)
    far = np.ones(got.shape, bool)
    far[:PATCH + 16, :PATCH + 16] = False
    offset = float(np.mean(np.abs(got - clean)[far]))
    assert offset < 0.25, offset
    assert float(np.mean(np.abs(undeclared - clean)[far])) > 20 * max(offset, 0.05)  # the effect is real


def test_numpy_predict_keeps_a_nodata_value_out_of_the_statistics(nodata_scene):
    w = nodata_scene
    patched, zeroed, right = (read_image(w / f"{n}.tif") for n in ("L_undeclared", "L_zero", "R"))
    got = rsadapt.predict(ZOO, patched, right, nodata=NODATA)
    control = rsadapt.predict(ZOO, zeroed, right)
    np.testing.assert_array_equal(got, control)
    assert np.isnan(got[:PATCH, :PATCH]).all() and np.isfinite(got[PATCH:, PATCH:]).all()


def test_scene_statistics_exclude_the_nodata_value(nodata_scene):
    from rsadapt.predict import ArrayRaster, scene_band_stats

    patched = read_image(nodata_scene / "L_undeclared.tif")
    mean, std = scene_band_stats(ArrayRaster(patched), rows=40, nodata=NODATA)
    data = patched[PATCH:].reshape(-1, 3).tolist() + patched[:PATCH, PATCH:].reshape(-1, 3).tolist()
    data = np.asarray(data, np.float64)
    np.testing.assert_allclose(mean, data.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(std, data.std(axis=0), rtol=1e-7)


# -- item 1: declared nodata and NaN in datasets: stats, eval, train --------------------------------------
@pytest.fixture(scope="module")
def nodata_datasets(tmp_path_factory):
    """Folder datasets of one pair with ground truth: the left view's corner declared nodata (65535),
    the same corner 0 (control), and a float32 one whose corner is NaN."""
    w = tmp_path_factory.mktemp("nodata_datasets")
    pair = generate_pair("us-suburban", "wv3", size=64, seed=5)
    left, right = pair.left.astype(np.uint16) * 8, pair.right.astype(np.uint16) * 8
    for name in ("declared", "zero", "nan"):
        for sub in ("left", "right", "disp"):
            (w / name / sub).mkdir(parents=True)
        write_tiff(w / name / "right" / "a.tif", right if name != "nan" else right.astype(np.float32))
        write_disparity_tiff(w / name / "disp" / "a.tif", pair.disp)
    image = left.copy()
    image[:16, :16] = NODATA
    write_tiff(w / "declared" / "left" / "a.tif", image, nodata=NODATA)
    image = left.copy()
    image[:16, :16] = 0
    write_tiff(w / "zero" / "left" / "a.tif", image)
    image = left.astype(np.float32)
    image[:16, :16] = np.nan
    write_tiff(w / "nan" / "left" / "a.tif", image)
    return w, left, right


def test_dataset_stats_leave_declared_nodata_out(nodata_datasets):
    from rsadapt.adapter import compute_stats

    w, left, right = nodata_datasets
    ds = rsadapt.load_dataset(f"folder:{w / 'declared'}")
    sample = ds[0]
    assert float(sample["left"][:, :16, :16].abs().max()) == 0  # read as the fill value
    stats = compute_stats(ds, progress=False)  # no --nodata: the file's declaration is enough
    keep = np.ones(left.shape[:2], bool)
    keep[:16, :16] = False
    values = np.concatenate([left[keep], right.reshape(-1, 3)]).astype(np.float64)
    np.testing.assert_allclose(stats.mean, values.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(stats.std, values.std(axis=0), rtol=1e-9)
    assert stats.count == [values.shape[0]] * 3 and stats.maximum[0] < NODATA


def test_eval_on_declared_nodata_equals_the_zero_fill_control(nodata_datasets, tmp_path, capsys):
    w, _, _ = nodata_datasets
    results = {}
    for name in ("declared", "zero"):
        out = tmp_path / f"{name}.json"
        assert main(["eval", "--model", ZOO, "--dataset", f"folder:{w / name}", "--json-out", str(out),
                     "--quiet"]) == 0
        results[name] = next(iter(json.loads(out.read_text())["datasets"].values()))
    assert capsys.readouterr().err == ""
    assert results["declared"]["epe"] == results["zero"]["epe"] and np.isfinite(results["zero"]["epe"])


def test_nan_pixels_never_reach_the_network_in_any_normalisation():
    from rsadapt.adapter import Stats

    torch.manual_seed(0)
    left = torch.rand(1, 3, 64, 64) * 200 + 20
    right = torch.roll(left, 2, dims=-1)
    with_nan, zeroed = left.clone(), left.clone()
    with_nan[:, :, 10:20, 30:40] = float("nan")
    with_nan[:, 1, 40, 5] = float("inf")
    zeroed[:, :, 10:20, 30:40] = 0
    zeroed[:, :, 40, 5] = 0
    stats = Stats(bands=3, mean=[120.0] * 3, std=[57.0] * 3, count=[1] * 3)
    for mode in ("image", "dataset"):
        torch.manual_seed(0)
        model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization=mode, stats=stats).eval()
        with torch.inference_mode():
            got = model(with_nan, right).disparity
            control = model(zeroed, right).disparity
        assert torch.isfinite(got).all(), mode  # before: NaN everywhere
        assert torch.equal(got, control), mode


def test_training_on_nan_pixels_is_training_on_fill_pixels(nodata_datasets, tmp_path):
    """A float dataset with a NaN corner trains (no non-finite loss) to the very weights of its zero-fill
    control."""
    from safetensors.torch import load_file

    from rsadapt.train import run_training

    w, _, _ = nodata_datasets
    zero_float = tmp_path / "zero_float"
    for sub in ("left", "right", "disp"):
        (zero_float / sub).mkdir(parents=True)
        for f in (w / "nan" / sub).iterdir():
            (zero_float / sub / f.name).write_bytes(f.read_bytes())
    image = read_image(zero_float / "left" / "a.tif")
    image[~np.isfinite(image).all(axis=-1)] = 0
    write_tiff(zero_float / "left" / "a.tif", image)
    finals = []
    for name, root in (("nan", w / "nan"), ("zero", zero_float)):
        cfg = {"model": {"arch": "hmsmnet_tiny"}, "adapter": {"normalization": "image", "disp_range": [-16, 16]},
               "data": {"train": f"folder:{root}", "val": f"folder:{root}", "batch_size": 1, "crop": None},
               "manner": "supervised", "optim": {"preset": "custom", "lr": 1e-3}, "epochs": 1,
               "steps_per_epoch": 2, "seed": 0, "device": "cpu", "log": {"quiet": True, "curves": False}}
        result = run_training(cfg, tmp_path / f"run_{name}", quiet=True)
        assert result.steps == 2 and all(np.isfinite(h["loss"]) for h in result.history if h.get("loss") is not None)
        finals.append(load_file(Path(result.final_dir) / "model.safetensors"))
    assert finals[0].keys() == finals[1].keys()
    assert all(torch.equal(finals[0][k], finals[1][k]) for k in finals[0])


# -- item 1: recommend's statistics ------------------------------------------------------------------
def test_recommend_radiometry_and_census_scaling_ignore_fill_pixels():
    from rsadapt.classic import to_gray_u8
    from rsadapt.recommend.descriptors import crop_descriptors, radiometry

    left, right = _uint16_pair(96, seed=7)
    framed = np.zeros((128, 128, 3), np.uint16)  # the same image inside a black (nodata) frame
    framed[16:112, 16:112] = left
    framed_r = np.zeros_like(framed)
    framed_r[16:112, 16:112] = right
    inner = (slice(16, 112), slice(16, 112))
    np.testing.assert_allclose(radiometry(framed, 11), radiometry(left, 11), rtol=1e-9, atol=1e-12)
    z = framed.astype(np.float32) / 300.0 - 2.0  # z-score-like values with the frame at exactly 0
    z[:16], z[112:], z[:, :16], z[:, 112:] = 0, 0, 0, 0
    np.testing.assert_array_equal(to_gray_u8(z, None)[inner], to_gray_u8(z[inner], None))
    # the whole descriptor set of the framed crop: its radiometry is that of the image itself
    d = crop_descriptors(framed, framed_r, 11, search_range=(-16, 16))
    assert np.allclose(d["radiometry"], radiometry(left, 11)) and all(np.isfinite(v).all() for v in d.values())


def test_recommend_encoder_input_ignores_fill_pixels():
    from rsadapt.recommend.encoder import FixedEncoder

    left, _ = _uint16_pair(64, seed=9)
    framed = np.zeros((96, 96, 3), np.float32)
    framed[16:80, 16:80] = left
    enc = FixedEncoder(torch.nn.Identity(), 3, "identity")
    x = enc._input(framed, 11)[0]
    assert float(x[:, :16].abs().max()) == 0 and float(x[:, 80:].abs().max()) == 0
    inner = x[:, 16:80, 16:80].reshape(3, -1)
    np.testing.assert_allclose(inner.mean(dim=1).numpy(), 0, atol=1e-5)
    np.testing.assert_allclose(inner.std(dim=1).numpy(), 1, atol=1e-5)


# -- item 2: adapt on a target with a NaN patch ---------------------------------------------------------
@pytest.fixture(scope="module")
def start_model(tmp_path_factory):
    torch.manual_seed(0)
    model = rsadapt.adapt("hmsmnet_tiny", disp_range=(-16, 16), normalization="image")
    folder = tmp_path_factory.mktemp("start") / "tiny"
    zoo.save_pretrained(model, folder, tag="t")
    return folder


def _target(root: Path, patch_value: float) -> Path:
    """Two float32 128² pairs in US3D layout; pair 0's left view has a 10×10 patch of ``patch_value``."""
    root.mkdir(parents=True)
    for i in range(2):
        pair = generate_pair("us-suburban", "wv3", size=128, seed=40 + i)
        left, right = pair.left.astype(np.float32), pair.right.astype(np.float32)
        if i == 0:
            left[50:60, 50:60] = patch_value
        write_tiff(root / f"T{i}_LEFT_RGB.tif", left)
        write_tiff(root / f"T{i}_RIGHT_RGB.tif", right)
    return root


def _adapt_args(target: Path, start: Path, out: Path) -> list[str]:
    return ["adapt", "--dataset", f"us3d:{target}", "--model", f"local-dir:{start}", "--out", str(out),
            "--steps", "4", "--eval-every", "2", "--crop", "64", "--val-crop", "96", "--quiet"]


@pytest.fixture(scope="module")
def nan_target(tmp_path_factory):
    w = tmp_path_factory.mktemp("nan_target")
    return _target(w / "nan", np.nan), _target(w / "zero", 0.0)


def test_adapt_treats_a_nan_patch_as_nodata_with_one_warning(nan_target, start_model, tmp_path, capsys):
    from rsadapt.adaptation import write_sources

    nan_root, zero_root = nan_target
    out = tmp_path / "adapted"
    capsys.readouterr()
    assert main(_adapt_args(nan_root, start_model, out)) == 0
    err = capsys.readouterr().err.splitlines()
    # one line, counted once (100 pixels, not 300 band values); no relabelled numpy warning, no skipped sample
    assert len(err) == 1 and err[0].startswith("rsadapt: warning:"), err
    assert "100 NaN/Inf pixel(s)" in err[0] and "P0000_T0" in err[0] and "nodata" in err[0]
    report = json.loads((out / "report.json").read_text())
    pseudo = read_disparity(out / "sources" / f"{report['pairs'][0]}_LEFT_DSP.tif", None)
    assert np.isnan(pseudo[50:60, 50:60]).all()
    assert np.isfinite(pseudo).mean() > 0.01  # before: 100 % NaN, the pair lost
    # the pair is the zero-fill control's exactly: its pseudo field and its re-aligned images
    model = zoo.load_model(f"local-dir:{start_model}", pretrained=True).eval()
    ids, _ = write_sources(rsadapt.load_dataset(f"us3d:{zero_root}", gt=False), model, tmp_path / "control",
                           max_pairs=2, quiet=True)
    assert ids == report["pairs"]
    for ident in ids:
        np.testing.assert_array_equal(read_disparity(out / "sources" / f"{ident}_LEFT_DSP.tif", None),
                                      read_disparity(tmp_path / "control" / f"{ident}_LEFT_DSP.tif", None))
        for view in ("LEFT", "RIGHT"):
            np.testing.assert_array_equal(read_image(out / "sources" / f"{ident}_{view}_RGB.tif"),
                                          read_image(tmp_path / "control" / f"{ident}_{view}_RGB.tif"))
    assert np.isfinite(report["ce_before"]) and np.isfinite(report["ce_after"])


def test_realtex_keeps_nodata_texture_out_of_both_views(tmp_path):
    """A source with a black hole: the warped crops keep the hole at 0 in both views, unlabelled."""
    from rsadapt.data.realtex import _Source, RealTextureDataset

    pair = generate_pair("us-suburban", "wv3", size=96, seed=11)
    image = pair.left.astype(np.float32)
    image[30:60, 40:70] = 0
    ds = RealTextureDataset([_Source("s", image, None, None, 8)], 6, 0, size=48, spec="realtex:test",
                            field="synth", max_disp=8)
    for i in range(len(ds)):
        s = ds.load_raw(i)
        hole = ~(s["left"] != 0).any(dim=0)
        assert torch.equal(s["valid"][0], ~hole)
        assert torch.isnan(s["disp"][0][hole]).all() and torch.isfinite(s["disp"][0][~hole]).all()
        no_data_right = ~(s["right"] != 0).any(dim=0)
        assert torch.isnan(s["disp_right"][0][no_data_right]).all()
        if hole.any():
            assert no_data_right.any()  # the hole is warped into the right view, still nodata


def test_realtex_real_crop_without_any_label_becomes_a_warped_crop():
    """A source whose pseudo field is empty where a real crop is drawn gives a warped crop (exact labels)
    instead of a sample with no valid pixel, which the trainer would skip (the issue's lost half)."""
    from rsadapt.data.realtex import _Source, RealTextureDataset

    pair = generate_pair("us-suburban", "wv3", size=96, seed=12)
    disp = pair.disp.copy()
    disp[:, :] = np.nan
    disp[:8, :8] = 1.0  # a few labels, far from most crops
    src = _Source("s", pair.left.astype(np.float32), pair.right.astype(np.float32), disp, 8)
    ds = RealTextureDataset([src], 12, 0, size=48, spec="realtex:test", field="synth", max_disp=8, real=1.0)
    fields = []
    for i in range(len(ds)):
        s = ds.load_raw(i)
        fields.append(s["meta"]["field"])
        assert bool(s["valid"].any()), s["meta"]
    assert "synth" in fields  # some draws held no label at all and were warped instead


# -- item 16: adapt retries, resumes, and says what size it needs ---------------------------------------
@pytest.fixture(scope="module")
def small_target(tmp_path_factory):
    w = tmp_path_factory.mktemp("small")
    _target(w / "t128", 0.0)
    return w


def test_adapt_names_the_size_a_small_target_needs(small_target, capsys):
    w = small_target
    line = _assert_bad_input(["adapt", "--dataset", f"us3d:{w / 't128'}", "--model", ZOO, "--out", str(w / "o"),
                              "--crop", "64", "--quiet"], w, capsys, "128x128")
    assert "188x64" in line and "realtex" not in line and "size + margin" not in line
    assert not (w / "o").exists()


@pytest.mark.parametrize("name, extra, fragment", [
    ("crop-below-the-smallest", ["--crop", "16"], "--crop must be ≥ 32"),
    ("crop-larger-than-the-pairs", ["--crop", "120"], "use --crop 100 or less"),
    ("resume-without-a-run", ["--resume"], "no adapt run to resume"),
])
def test_adapt_bad_inputs(small_target, start_model, capsys, name, extra, fragment):
    w = small_target
    out = w / "fresh"
    if name == "resume-without-a-run":
        out.mkdir(exist_ok=True)
    args = _adapt_args(w / "t128", start_model, out)
    crop = args.index("--crop")
    args = args[:crop] + args[crop + 2:] + extra if "--crop" in extra else args + extra
    _assert_bad_input(args, w, capsys, fragment)
    assert not out.exists() or not any(out.iterdir())


def test_failed_adapt_leaves_nothing_so_the_retry_runs(nan_target, start_model, tmp_path, monkeypatch, capsys):
    import rsadapt.train

    zero_root = nan_target[1]
    out = tmp_path / "retry"

    def fail(*args, **kwargs):
        raise RsadaptError("training failed (simulated)")

    monkeypatch.setattr(rsadapt.train, "run_training", fail)
    capsys.readouterr()
    assert main(_adapt_args(zero_root, start_model, out)) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0] == "rsadapt: error: training failed (simulated)"
    assert not out.exists()  # before: run/ and sources/ stayed, and the retry was refused
    monkeypatch.undo()
    assert main(_adapt_args(zero_root, start_model, out)) == 0
    assert (out / "final" / "model.safetensors").is_file() and (out / "report.json").is_file()


def test_killed_adapt_resumes_to_the_uninterrupted_result(nan_target, start_model, tmp_path, capsys):
    from safetensors.torch import load_file

    zero_root = nan_target[1]
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    assert main(_adapt_args(zero_root, start_model, reference)) == 0
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))
    driver = Path(__file__).parent / "kill_driver.py"  # the trainer crashes right after its step-3 checkpoint
    proc = subprocess.run([sys.executable, str(driver), "3", "-m", *_adapt_args(zero_root, start_model, killed)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 17, proc.stderr  # killed after the step-3 checkpoint
    assert (killed / "run").is_dir() and not (killed / "final").exists()
    # a plain retry is refused in one line that says how to continue, and changes nothing
    line = _assert_bad_input(_adapt_args(zero_root, start_model, killed), tmp_path, capsys, "--resume")
    assert "unfinished" in line
    # resuming with other settings is refused too
    other = _adapt_args(zero_root, start_model, killed) + ["--resume"]
    other[other.index("--steps") + 1] = "6"
    assert "changed: --steps" in _assert_bad_input(other, tmp_path, capsys, "--resume with other settings")
    assert main(_adapt_args(zero_root, start_model, killed) + ["--resume"]) == 0
    got, want = (json.loads((d / "report.json").read_text()) for d in (killed, reference))
    assert got["ce_curve"] == want["ce_curve"] and got["pairs"] == want["pairs"] and got["steps"] == 4
    a, b = (load_file(d / "final" / "model.safetensors") for d in (killed, reference))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # a finished run is not resumed again
    _assert_bad_input(_adapt_args(zero_root, start_model, killed) + ["--resume"], tmp_path, capsys,
                      "finished adaptation")


# -- item 16: checkpoint messages ------------------------------------------------------------------
class _NeedsCode:
    def __reduce__(self):
        return (os.getcwd, ())


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    import argparse

    w = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    net = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=3)
    sd = net.state_dict()
    torch.save({"state_dict": sd, "args": argparse.Namespace(lr=0.1)}, w / "namespace.pth")
    torch.save({"model": _NeedsCode()}, w / "code.pth")
    torch.save({"checkpoint": {"state_dict": sd}, "epoch": 7}, w / "double.pth")
    torch.save({"model": {"state_dict": {f"module.{k}": v for k, v in sd.items()}}}, w / "double_dp.pth")
    torch.save({"generator": sd, "discriminator": {"w": torch.zeros(2)}}, w / "two.pth")
    return w, sd


@pytest.mark.parametrize("name, culprit", [("namespace", "argparse.Namespace"),
                                           ("code", f"{os.getcwd.__module__}.getcwd")])
def test_pickle_refusal_is_one_complete_sentence(checkpoints, capsys, name, culprit):
    w, _ = checkpoints
    line = _assert_bad_input(["convert", "hmsmnet_tiny", "--src", str(w / f"{name}.pth"), "--disp-range", "-16",
                              "16", "--normalization", "image", "--out", str(w / "conv")], w, capsys,
                             "refused: the checkpoint needs arbitrary code to unpickle")
    assert f"(it stores {culprit}" in line and "\x1b" not in line and "Weights only load failed" not in line
    assert line.endswith("and convert that") and line.count("(") == line.count(")")


@pytest.mark.parametrize("name", ["double", "double_dp"])
def test_doubly_wrapped_checkpoint_is_unwrapped(checkpoints, tmp_path, name):
    from rsadapt.nn.weights import read_checkpoint

    w, sd = checkpoints
    state = read_checkpoint(w / f"{name}.pth")  # before: "the checkpoint holds no tensors"
    assert state.keys() == sd.keys() and all(torch.equal(state[k], sd[k]) for k in sd)
    out = tmp_path / "conv"
    assert main(["convert", "hmsmnet_tiny", "--src", str(w / f"{name}.pth"), "--disp-range", "-16", "16",
                 "--normalization", "image", "--out", str(out)]) == 0
    model = zoo.load_model(f"local-dir:{out}", pretrained=True)
    got = model.network.state_dict()
    assert all(torch.equal(got[k], sd[k]) for k in sd)


def test_a_checkpoint_with_several_state_dicts_names_them(checkpoints, capsys):
    w, _ = checkpoints
    line = _assert_bad_input(["convert", "hmsmnet_tiny", "--src", str(w / "two.pth"), "--disp-range", "-16", "16",
                              "--normalization", "image", "--out", str(w / "conv")], w, capsys,
                             "several state_dicts")
    assert "'generator'" in line and "'discriminator'" in line
