"""rsadapt export: every zoo model as ONNX, checked with onnxruntime against torch (≤ 1e-3 px), the raw-input
contract (NaN pixels, nodata mask), the cummax/cummin scan, TorchScript, and the CLI's errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import rsadapt
from rsadapt import export
from rsadapt.cli.main import main

onnx = pytest.importorskip("onnx", reason="onnx is in the dev extras")
ort = pytest.importorskip("onnxruntime", reason="onnxruntime is in the dev extras")
pytest.importorskip("onnxscript", reason="onnxscript is in the dev extras")

TOLERANCE = 1e-3  # px


def _zoo_tags():
    from rsadapt import zoo

    return zoo.list_tags()


@pytest.mark.parametrize("dtype", [torch.int64, torch.float32])
@pytest.mark.parametrize("largest", [True, False])
@pytest.mark.parametrize("dim", [-1, 1])
def test_the_cumulative_scan_is_torchs_cummax_cummin_with_its_tie_rule(dtype, largest, dim):
    gen = torch.Generator().manual_seed(0)
    x = torch.randint(-3, 4, (2, 5, 37), generator=gen).to(dtype)  # few values: many ties
    values, indices = export.cumulative_extreme(x, dim, largest)
    ref = (torch.cummax if largest else torch.cummin)(x, dim)
    assert torch.equal(values, ref.values) and torch.equal(indices, ref.indices)
    # the fixed step count of a dynamic graph gives the same answer
    values16, indices16 = export.cumulative_extreme(x, dim, largest, steps=export.MAX_SCAN_STEPS)
    assert torch.equal(values16, ref.values) and torch.equal(indices16, ref.indices)


def test_the_onnx_scan_runs_in_onnxruntime_at_any_width(tmp_path):
    class Fill(torch.nn.Module):
        def forward(self, valid):
            index = torch.arange(valid.shape[-1]).expand_as(valid)
            left = torch.where(valid, index, torch.full_like(index, -1)).cummax(-1)
            right = torch.where(valid, index, torch.full_like(index, 10 ** 6)).cummin(-1)
            return left.values, left.indices, right.values, right.indices

    gen = torch.Generator().manual_seed(0)
    example = torch.rand(1, 1, 3, 20, generator=gen) > 0.6
    width = torch.export.Dim("width", min=2)
    program = torch.onnx.export(Fill(), (example,), dynamo=True, dynamic_shapes=({3: width},),
                                custom_translation_table=export.TRANSLATIONS, opset_version=export.OPSET)
    program.save(str(tmp_path / "scan.onnx"))
    session = ort.InferenceSession(str(tmp_path / "scan.onnx"), providers=["CPUExecutionProvider"])
    for w in (20, 7, 301):
        valid = torch.rand(1, 1, 3, w, generator=gen) > 0.6
        got = session.run(None, {session.get_inputs()[0].name: valid.numpy()})
        for a, b in zip(got, Fill()(valid)):
            np.testing.assert_array_equal(a, b.numpy())


def _raw_pair_with_holes(model, h, w):
    left, right = export.example_inputs(model, h, w, seed=5)
    left[:, :, 3, 5] = float("nan")  # one NaN band: the pixel is nodata
    right[:, 1, 7, 9] = float("inf")
    left[:, :, -6:, :] = 0  # a black border
    return left, right


@pytest.mark.parametrize("tag", _zoo_tags())
def test_every_zoo_model_exports_and_onnxruntime_matches_torch(tmp_path, tag):
    from rsadapt import zoo

    model = zoo.load_model(tag).eval()
    out = tmp_path / f"{tag}.onnx"
    info = export.export_onnx(model, out, height=64, width=96)
    assert info["size"] == [64, 96] and info["arch"] == model.arch
    sizes = [(64, 96)] + ([export.second_size(64, 96)] if info["dynamic"] else [])
    diffs = export.onnx_max_difference(out, model, sizes)
    print(f"{tag}: dynamic={info['dynamic']} export {info['export_s']} s, max |ort - torch| px {diffs}")
    assert max(diffs.values()) <= TOLERANCE, diffs
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    # raw input straight in: non-finite pixels and the black border handled inside the graph
    left, right = _raw_pair_with_holes(model, 64, 96)
    disp, valid = session.run(None, {"left": left.numpy(), "right": right.numpy()})
    with torch.inference_mode():
        ref = model(export.zero_nonfinite(left), export.zero_nonfinite(right)).disparity.numpy()
    assert disp.shape == (1, 1, 64, 96) and valid.dtype == np.bool_
    assert not valid[0, 0, 3, 5] and not valid[0, 0, -6:].any() and valid[0, 0, :-6].sum() == 58 * 96 - 1
    assert np.isfinite(disp).all() and np.abs(disp - ref)[valid].max() <= TOLERANCE
    lo, hi = model.disp_range
    assert disp[valid].min() >= lo - 1 and disp[valid].max() <= hi  # signed range restored inside the graph
    meta = {p.key: p.value for p in onnx.load(str(out), load_external_data=False).metadata_props}
    card = json.loads(meta["rsadapt.card"])
    assert card["arch"] == model.arch and card["disp_range"] == list(model.disp_range)
    if not info["dynamic"]:  # a pinned size is refused at run time, never silently wrong
        reason = export.FIXED_SIZE[rsadapt.model_entry(model.arch).family]  # every shipped family is listed
        assert info["note"] == f"fixed size: {reason}"
        other = export.example_inputs(model, 80, 128)
        with pytest.raises(Exception, match="[Ii]nvalid dimensions|INVALID_ARGUMENT"):
            session.run(None, {"left": other[0].numpy(), "right": other[1].numpy()})


def _tiny_model():
    torch.manual_seed(0)
    net = rsadapt.create_model("gwc_timm_tiny", disp_range=(0, 16))
    return rsadapt.adapt(net, disp_range=(-8, 8), normalization="image").eval()


def test_torchscript_export_matches_eager_at_its_size(tmp_path):
    torch.manual_seed(0)
    model = rsadapt.adapt(rsadapt.create_model("hmsmnet_tiny", disp_range=(-8, 8)), disp_range=(-8, 8),
                          normalization="image").eval()
    info = export.export_torchscript(model, tmp_path / "tiny.pt", height=48, width=64)
    assert info["dynamic"] is False
    diff = export.torchscript_max_difference(tmp_path / "tiny.pt", model, 48, 64)
    assert diff["48x64"] <= TOLERANCE
    extra = {"rsadapt.card.json": ""}
    torch.jit.load(str(tmp_path / "tiny.pt"), _extra_files=extra)
    assert json.loads(extra["rsadapt.card.json"])["arch"] == "hmsmnet_tiny"


def test_torchscript_of_a_shifted_range_is_a_clear_error(tmp_path):
    """The shift strategy computes its crop from the width in Python, which tracing turns into a tensor."""
    with pytest.raises(rsadapt.RsadaptError, match="gwc_timm_tiny: cannot be traced to TorchScript.*--format onnx"):
        export.export_torchscript(_tiny_model(), tmp_path / "tiny.pt", height=48, width=64)


def test_cli_export_writes_a_checked_onnx_file(tmp_path, capsys):
    out = tmp_path / "tiny.onnx"
    code = main(["export", "--model", "hmsmnet_tiny", "--disp-range", "-8", "8", "--normalization", "image",
                 "--size", "48", "64", "--static", "--out", str(out)])
    assert code == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["out"] == str(out) and info["format"] == "onnx" and info["dynamic"] is False
    assert set(info["max_abs_diff_px"]) == {"48x64"} and info["max_abs_diff_px"]["48x64"] <= TOLERANCE
    assert out.is_file() and not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("argv, message", [
    (["--size", "4", "64"], "--size must be at least 8 8"),
    (["--size", "48", "64", "--tolerance", "0"], "--tolerance must be a positive"),
    (["--size", "48", "64", "--format", "torchscript", "--dynamic"], "--dynamic needs --format onnx"),
])
def test_cli_export_bad_arguments_are_one_line_errors_and_keep_an_existing_output(tmp_path, capsys, argv, message):
    out = tmp_path / "model.onnx"
    out.write_bytes(b"previous export")
    code = main(["export", "--model", "hmsmnet_tiny", "--disp-range", "-8", "8", "--normalization", "image",
                 "--out", str(out), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err
    assert out.read_bytes() == b"previous export"


def test_cli_export_unknown_model_is_a_one_line_error(tmp_path, capsys):
    code = main(["export", "--model", "nonet.synth", "--size", "32", "32", "--out", str(tmp_path / "x.onnx")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "nonet" in err
    assert not (tmp_path / "x.onnx").exists()


@pytest.mark.parametrize("fmt, checker", [("torchscript", "torchscript_max_difference"),
                                          ("onnx", "onnx_max_difference")])
def test_cli_export_refuses_a_file_off_by_more_than_the_tolerance_in_either_format(tmp_path, capsys, monkeypatch,
                                                                                  fmt, checker):
    from rsadapt import export

    monkeypatch.setattr(export, checker, lambda *a, **k: {"48x64": 0.5})  # as if the trace had gone wrong
    out = tmp_path / "model.out"
    out.write_bytes(b"previous export")
    code = main(["export", "--model", "hmsmnet_tiny", "--disp-range", "-8", "8", "--normalization", "image",
                 "--size", "48", "64", "--static", "--format", fmt, "--out", str(out)])
    errors = [l for l in capsys.readouterr().err.splitlines() if l.startswith("rsadapt: error:")]  # torch warns too
    assert code == 2 and len(errors) == 1 and "0.5 px (> --tolerance 0.001)" in errors[0], errors
    assert out.read_bytes() == b"previous export" and not list(tmp_path.glob(".*.tmp"))
