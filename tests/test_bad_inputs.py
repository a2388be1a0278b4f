"""The bad-input table (issue 12): every verb, fed a bad image, ground truth, range, model, card, config,
output or plugin, exits 2 with exactly one stderr line starting ``rsadapt: error:``, no traceback, and
leaves every file that existed before byte-identical (no temp file left either).

All cases share one read-only workspace (module fixture) and run in-process; each snapshot compares the
whole workspace before and after."""
from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import tifffile

from rsadapt.cli.main import main
from rsadapt.io import write_disparity_tiff, write_pfm, write_png, write_tiff

ROOT = Path(__file__).resolve().parents[1]
ZOO_MODEL = ROOT / "zoo" / "hmsmnet_lite.synth"
P = ["predict", "--model", "hmsmnet_lite.synth", "--quiet"]
TINY = ["--model", "hmsmnet_tiny", "--disp-range", "-16", "16", "--normalization", "image"]


def huge_tiff(path: Path, compression=None, size=50000) -> None:
    """A few hundred bytes whose header declares a size x size float32 image."""
    tifffile.imwrite(path, np.ones((4, 4), np.float32), compression=compression)
    data = bytearray(path.read_bytes())
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        for code in (256, 257, 278):
            if code in page.tags:
                tag = page.tags[code]
                struct.pack_into({3: "<H", 4: "<I"}[tag.dtype], data, tag.valueoffset, size)
    path.write_bytes(bytes(data))


def _build(w: Path) -> None:
    rng = np.random.default_rng(0)
    left = (rng.random((64, 96, 3)) * 200 + 20).astype(np.uint8)
    write_tiff(w / "L.tif", left)
    write_tiff(w / "R.tif", np.roll(left, 2, axis=1))
    write_tiff(w / "R_small.tif", left[:40])
    write_tiff(w / "R_1band.tif", left[..., :1])
    gt = rng.uniform(-8, 8, (64, 96)).astype(np.float32)
    write_disparity_tiff(w / "gt.tif", gt)
    write_disparity_tiff(w / "gt_small.tif", gt[:10])
    write_disparity_tiff(w / "old.tif", gt)  # an existing output that must survive every failure
    write_pfm(w / "pred.pfm", gt)
    write_png(w / "gt8.png", np.zeros((64, 96), np.uint8))
    huge_tiff(w / "huge.tif")
    huge_tiff(w / "hugez.tif", compression="zlib")
    full = (w / "L.tif").read_bytes()
    (w / "trunc.tif").write_bytes(full[: len(full) // 3])
    (w / "empty.tif").write_bytes(b"")
    (w / "text.tif").write_text("this is not a TIFF\n")
    (w / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    (w / "image.bmp").write_bytes(b"BM" + b"\x00" * 60)
    (w / "badmagic.pfm").write_bytes(b"P7\n4 4\n-1\n" + b"\x00" * 64)
    (w / "hugedims.pfm").write_bytes(b"Pf\n100000 100000\n-1\n" + b"\x00" * 64)
    (w / "negdims.pfm").write_bytes(b"Pf\n-4 4\n-1\n" + b"\x00" * 64)
    (w / "zeroscale.pfm").write_bytes(b"Pf\n4 4\n0\n" + b"\x00" * 64)
    (w / "bad.npz").write_bytes(b"PK\x03\x04 not really a zip")
    np.savez(w / "two.npz", a=np.zeros((4, 4)), b=np.zeros((4, 4)))
    (w / "adir").mkdir()
    (w / "afile").write_text("a regular file\n")
    (w / "scenes" / "left").mkdir(parents=True)
    (w / "scenes" / "right").mkdir()
    (w / "pairs.txt").write_text("L.tif R.tif\nL.tif\n")
    (w / "pairs_ok.txt").write_text("L.tif R.tif\n")
    (w / "dup.txt").write_text("L.tif R.tif\nsub/L.tif R.tif\n")
    (w / "sub").mkdir()
    shutil.copy(w / "L.tif", w / "sub" / "L.tif")
    import torch

    import rsadapt

    torch.manual_seed(0)
    net = rsadapt.create_model("hmsmnet_tiny", disp_range=(-16, 16), in_chans=3)
    torch.save({"state_dict": net.state_dict()}, w / "tiny.pth")
    # models and cards
    (w / "fake.h5").write_text("not an HDF5 file\n")
    shutil.copytree(ZOO_MODEL, w / "pubzoo" / ZOO_MODEL.name)  # a zoo folder where the tag is taken
    for name in ("m_trunc", "m_badcard", "m_badjson", "m_flip", "m_nocard", "m_arch", "m_good"):
        shutil.copytree(ZOO_MODEL, w / name)
    wt = (w / "m_trunc" / "model.safetensors").read_bytes()
    (w / "m_trunc" / "model.safetensors").write_bytes(wt[: len(wt) // 2])
    flipped = bytearray(wt)
    flipped[-10] ^= 0x01
    (w / "m_flip" / "model.safetensors").write_bytes(bytes(flipped))
    card = json.loads((ZOO_MODEL / "card.json").read_text())
    (w / "m_badcard" / "card.json").write_text(json.dumps({**card, "disp_range": [10, -10]}))
    (w / "m_badjson" / "card.json").write_text((ZOO_MODEL / "card.json").read_text()[:50])
    (w / "m_nocard" / "card.json").unlink()
    (w / "m_arch" / "card.json").write_text(json.dumps({**card, "arch": "no_such_arch"}))
    shutil.copytree(ZOO_MODEL, w / "m_narrow")  # a teacher whose range cannot cover a (-64, 64) student
    (w / "m_narrow" / "card.json").write_text(json.dumps({**card, "disp_range": [-16, 16]}))
    # configs
    base = {"model": {"arch": "hmsmnet_tiny"}, "data": {"train": "synth:rural:2:0?size=32"}, "epochs": 1}
    (w / "c_ok.json").write_text(json.dumps(base))
    (w / "c_nan.json").write_text(json.dumps(base)[:-1] + ', "optim": {"lr": NaN}}')
    (w / "c_inf.json").write_text(json.dumps(base)[:-1] + ', "early_stop": {"min_delta": Infinity}}')
    (w / "c_broken.json").write_text('{"model": {"arch": ')
    (w / "c_binary.json").write_bytes(b"\xff\xfe\x00\x01")
    (w / "c_list.json").write_text("[1, 2]")
    (w / "c_unknown.json").write_text(json.dumps({**base, "optimiser": {}}))
    (w / "c_type.json").write_text(json.dumps({**base, "epochs": "ten"}))
    (w / "c_crop.json").write_text(json.dumps({**base, "data": {**base["data"], "crop": [0, 32]}}))
    (w / "c_range.json").write_text(json.dumps({**base, "adapter": {"disp_range": [8, -8]}}))
    (w / "c_manner.json").write_text(json.dumps({**base, "manner": "magic"}))
    (w / "study_bad.json").write_text('{"runs": ')
    # a run directory whose saved config is broken
    (w / "run_broken").mkdir()
    (w / "run_broken" / "config.json").write_text('{"model": ')


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    w = tmp_path_factory.mktemp("bad_inputs")
    _build(w)
    return w


def _snapshot(w: Path) -> dict[str, bytes]:
    return {str(p.relative_to(w)): p.read_bytes() for p in sorted(w.rglob("*")) if p.is_file()}


# (id, argv with {w} for the workspace, fragment the error line must contain, extra environment)
CASES = [
    # -- images ------------------------------------------------------------------------------------
    ("predict-missing-left", P + ["--left", "{w}/nope.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "nope.tif", {}),
    ("predict-left-is-dir", P + ["--left", "{w}/adir", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "not a file", {}),
    ("predict-empty-tiff", P + ["--left", "{w}/empty.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "empty.tif", {}),
    ("predict-text-as-tiff", P + ["--left", "{w}/text.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "text.tif", {}),
    ("predict-truncated-tiff", P + ["--left", "{w}/trunc.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "trunc.tif", {}),
    ("predict-huge-header", P + ["--left", "{w}/huge.tif", "--right", "{w}/huge.tif", "--out", "{w}/o.tif"], "declares a 50000x50000", {}),
    ("predict-huge-header-zlib", P + ["--left", "{w}/hugez.tif", "--right", "{w}/hugez.tif", "--out", "{w}/o.tif"], "cannot hold", {}),
    ("predict-bad-png", P + ["--left", "{w}/bad.png", "--right", "{w}/bad.png", "--out", "{w}/o.tif"], "bad.png", {}),
    ("predict-bmp", P + ["--left", "{w}/image.bmp", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "unsupported image extension", {}),
    ("predict-pfm-bad-magic", P + ["--left", "{w}/badmagic.pfm", "--right", "{w}/badmagic.pfm", "--out", "{w}/o.tif"], "magic", {}),
    ("predict-size-mismatch", P + ["--left", "{w}/L.tif", "--right", "{w}/R_small.tif", "--out", "{w}/o.tif"], "R_small.tif", {}),
    ("predict-band-mismatch", P + ["--left", "{w}/L.tif", "--right", "{w}/R_1band.tif", "--out", "{w}/old.tif"], "band", {}),
    ("predict-bad-npz", P + ["--left", "{w}/bad.npz", "--right", "{w}/bad.npz", "--out", "{w}/o.tif"], "bad.npz", {}),
    # -- ground truth / metrics --------------------------------------------------------------------
    ("metrics-missing-gt", ["metrics", "--pred", "{w}/pred.pfm", "--gt", "{w}/nope.tif"], "nope.tif", {}),
    ("metrics-huge-header", ["metrics", "--pred", "{w}/huge.tif", "--gt", "{w}/gt.tif"], "declares a 50000x50000", {}),
    ("metrics-huge-pfm", ["metrics", "--pred", "{w}/hugedims.pfm", "--gt", "{w}/gt.tif"], "hugedims.pfm", {}),
    ("metrics-negative-pfm", ["metrics", "--pred", "{w}/negdims.pfm", "--gt", "{w}/gt.tif"], "negdims.pfm", {}),
    ("metrics-zero-scale-pfm", ["metrics", "--pred", "{w}/zeroscale.pfm", "--gt", "{w}/gt.tif"], "scale", {}),
    ("metrics-8bit-png-gt", ["metrics", "--pred", "{w}/pred.pfm", "--gt", "{w}/gt8.png"], "16-bit", {}),
    ("metrics-rgb-as-disparity", ["metrics", "--pred", "{w}/L.tif", "--gt", "{w}/gt.tif"], "one band", {}),
    ("metrics-size-mismatch", ["metrics", "--pred", "{w}/pred.pfm", "--gt", "{w}/gt_small.tif"], "10x96", {}),
    ("metrics-two-array-npz", ["metrics", "--pred", "{w}/two.npz", "--gt", "{w}/gt.tif"], "two.npz", {}),
    ("metrics-bad-nodata", ["metrics", "--pred", "{w}/pred.pfm", "--gt", "{w}/gt.tif", "--nodata", "abc"], "abc", {}),
    ("metrics-bad-range", ["metrics", "--pred", "{w}/pred.pfm", "--gt", "{w}/gt.tif", "--disp-range", "5", "-5"], "5", {}),
    ("metrics-truncated-tiff", ["metrics", "--pred", "{w}/trunc.tif", "--gt", "{w}/gt.tif"], "trunc.tif", {}),
    # -- ranges, tiling, devices -------------------------------------------------------------------
    ("predict-huge-range", ["predict", *TINY[:2], "--disp-range", "-100000", "100000", "--normalization", "image",
                            "--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/old.tif", "--quiet"],
     "-100000 100000", {"RSADAPT_MEMORY_LIMIT": "256M"}),
    ("eval-huge-range", ["eval", *TINY[:2], "--disp-range", "-100000", "100000", "--normalization", "image",
                         "--dataset", "synth:rural:1:0?size=32", "--quiet"], "limit", {"RSADAPT_MEMORY_LIMIT": "64M"}),
    ("predict-reversed-range", ["predict", *TINY[:2], "--disp-range", "16", "-16", "--normalization", "image",
                                "--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif"], "16", {}),
    ("predict-range-on-zoo-model", P + ["--disp-range", "-8", "8", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                                        "--out", "{w}/o.tif"], "--disp-range", {}),
    ("predict-tile-1", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif", "--tile", "1",
                            "--overlap", "0"], "--overlap 0", {}),
    ("predict-tile-below-divisor", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                        "--tile", "8", "--overlap", "4"], "divisor", {}),
    ("predict-negative-tile", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif", "--tile", "-5"],
     "--tile must be a positive", {}),
    ("predict-negative-overlap", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                      "--overlap", "-3"], "--overlap must be a positive", {}),
    ("predict-overlap-word", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                  "--overlap", "lots"], "lots", {}),
    ("predict-overlap-ge-tile", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                     "--tile", "64", "--overlap", "64"], "smaller than --tile", {}),
    ("eval-negative-tile", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--tile", "-1"], "--tile", {}),
    ("predict-device-cuda", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                 "--device", "cuda:7"], "cuda:7", {}),
    ("predict-device-tpu", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                "--device", "tpu9"], "tpu9", {}),
    ("eval-device-tpu", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--device", "tpu9"], "tpu9", {}),
    ("eval-max-samples-0", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--max-samples", "0"], "--max-samples", {}),
    # -- models and cards --------------------------------------------------------------------------
    ("predict-unknown-model", ["predict", "--model", "nosuchmodel", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                               "--out", "{w}/o.tif"], "nosuchmodel", {}),
    ("predict-unknown-zoo-tag", ["predict", "--model", "hmsmnet_lite.nope", "--left", "{w}/L.tif", "--right",
                                 "{w}/R.tif", "--out", "{w}/o.tif"], "hmsmnet_lite.nope", {}),
    ("predict-missing-model-dir", ["predict", "--model", "{w}/no-model", "--left", "{w}/L.tif", "--right",
                                   "{w}/R.tif", "--out", "{w}/o.tif"], "no-model", {}),
    ("predict-truncated-weights", ["predict", "--model", "{w}/m_trunc", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                                   "--out", "{w}/old.tif"], "m_trunc", {}),
    ("predict-flipped-weights", ["predict", "--model", "{w}/m_flip", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                                 "--out", "{w}/old.tif"], "m_flip", {}),
    ("predict-invalid-card", ["predict", "--model", "{w}/m_badcard", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                              "--out", "{w}/o.tif"], "disp_range", {}),
    ("predict-card-not-json", ["predict", "--model", "{w}/m_badjson", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                               "--out", "{w}/o.tif"], "card.json", {}),
    ("predict-no-card", ["predict", "--model", "{w}/m_nocard", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                         "--out", "{w}/o.tif"], "m_nocard", {}),
    ("predict-card-unknown-arch", ["predict", "--model", "{w}/m_arch", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                                   "--out", "{w}/o.tif"], "no_such_arch", {}),
    ("eval-bare-arch-no-range", ["eval", "--model", "hmsmnet_tiny", "--dataset", "synth:rural:1:0?size=32"],
     "--disp-range", {}),
    ("zoo-info-unknown", ["zoo", "info", "nosuch.tag"], "nosuch.tag", {}),
    ("zoo-verify-unknown", ["zoo", "verify", "nosuch.tag"], "nosuch.tag", {}),
    ("zoo-publish-path-tag", ["zoo", "publish", "{w}/m_good", "--tag", "x/../../esc", "--zoo", "{w}/zoo"],
     "is not a tag", {}),
    ("zoo-publish-empty-tag", ["zoo", "publish", "{w}/m_good", "--tag", "", "--zoo", "{w}/zoo"], "is not a tag", {}),
    ("zoo-publish-bad-dataset", ["zoo", "publish", "{w}/m_good", "--tag", "t", "--zoo", "{w}/zoo",
                                 "--dataset", "bogus:nowhere"], "bogus", {}),
    ("zoo-publish-onto-existing", ["zoo", "publish", "{w}/m_good", "--tag", "synth", "--zoo", "{w}/pubzoo"],
     "already published", {}),
    ("zoo-import-unknown-tag", ["zoo", "import", "nosuch.tag", "--src", "{w}/afile", "--zoo", "{w}/zoo"],
     "no known source for 'nosuch.tag'", {}),
    ("zoo-import-wrong-file", ["zoo", "import", "dsmnet.us3d", "--src", "{w}/afile", "--zoo", "{w}/zoo"],
     "is not the FullModel.h5", {}),
    ("zoo-import-missing-file", ["zoo", "import", "dsmnet.us3d", "--src", "{w}/nope.h5", "--zoo", "{w}/zoo"],
     "nope.h5: file not found", {}),
    ("zoo-load-not-imported", ["predict", "--model", "dsmnet.us3d", "--left", "{w}/L.tif", "--right", "{w}/R.tif",
                               "--out", "{w}/o.tif"], "rsadapt zoo import dsmnet.us3d", {}),
    ("convert-keras-not-hdf5", ["convert", "dsmnet_tiny", "--src", "{w}/fake.h5", "--disp-range", "-64", "64",
                                "--normalization", "image", "--out", "{w}/conv"], "cannot read Keras HDF5", {}),
    ("convert-keras-into-a-torch-only-arch", ["convert", "hmsmnet_lite", "--src", "{w}/fake.h5", "--disp-range",
                                              "-16", "16", "--normalization", "image", "--out", "{w}/conv"],
     "fake.h5", {}),
    ("convert-missing-src", ["convert", "hmsmnet_tiny", "--src", "{w}/nope.pth", "--disp-range", "-16", "16",
                             "--normalization", "image", "--out", "{w}/conv"], "nope.pth", {}),
    ("convert-text-src", ["convert", "hmsmnet_tiny", "--src", "{w}/afile", "--disp-range", "-16", "16",
                          "--normalization", "image", "--out", "{w}/conv"], "afile", {}),
    ("models-json-bad-pattern", ["eval", "--model", "local-dir:{w}/afile", "--dataset", "synth:rural:1:0?size=32"],
     "afile", {}),
    # -- datasets and specs ------------------------------------------------------------------------
    ("eval-unknown-kind", ["eval", *TINY, "--dataset", "nosuchkind:/x"], "nosuchkind", {}),
    ("eval-missing-root", ["eval", *TINY, "--dataset", "us3d:{w}/nope"], "nope", {}),
    ("eval-bad-spec-option", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=abc"], "size", {}),
    ("inspect-not-a-spec", ["inspect", "{w}/L.tif"], "L.tif", {}),
    ("stats-unknown-kind", ["stats", "nosuchkind:/x"], "nosuchkind", {}),
    ("synth-bad-region", ["synth", "--region", "atlantis", "--out", "{w}/synth_out"], "atlantis", {}),
    ("synth-bad-size", ["synth", "--size", "-4", "--out", "{w}/synth_out"], "size", {}),
    # -- configs -----------------------------------------------------------------------------------
    ("train-nan-config", ["train", "--config", "{w}/c_nan.json", "--print-config"], "optim.lr must be a finite", {}),
    ("train-inf-config", ["train", "--config", "{w}/c_inf.json", "--print-config"], "min_delta must be a finite", {}),
    ("train-set-nan", ["train", "--config", "{w}/c_ok.json", "--set", "optim.lr=NaN", "--print-config"], "finite", {}),
    ("train-broken-json", ["train", "--config", "{w}/c_broken.json", "--print-config"], "c_broken.json", {}),
    ("train-binary-config", ["train", "--config", "{w}/c_binary.json", "--print-config"], "c_binary.json", {}),
    ("train-list-config", ["train", "--config", "{w}/c_list.json", "--print-config"], "c_list.json", {}),
    ("train-unknown-key", ["train", "--config", "{w}/c_unknown.json", "--print-config"], "optimiser", {}),
    ("train-wrong-type", ["train", "--config", "{w}/c_type.json", "--print-config"], "epochs", {}),
    ("train-bad-crop", ["train", "--config", "{w}/c_crop.json", "--print-config"], "data.crop", {}),
    ("train-bad-range", ["train", "--config", "{w}/c_range.json", "--print-config"], "adapter.disp_range", {}),
    ("train-bad-manner", ["train", "--config", "{w}/c_manner.json", "--print-config"], "manner", {}),
    ("train-missing-config", ["train", "--config", "{w}/nope.json", "--out", "{w}/run"], "nope.json", {}),
    ("train-resume-broken-config", ["train", "--out", "{w}/run_broken", "--resume"], "run_broken", {}),
    ("train-resume-no-run", ["train", "--config", "{w}/c_ok.json", "--out", "{w}/no_run", "--resume"], "no_run", {}),
    ("study-broken-config", ["study", "--config", "{w}/study_bad.json", "--out", "{w}/study_out"], "study_bad.json", {}),
    # -- outputs -----------------------------------------------------------------------------------
    ("predict-out-is-left", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/L.tif"], "input", {}),
    ("predict-out-is-right", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/R.tif"], "input", {}),
    ("predict-right-out-is-out", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/old.tif",
                                      "--right-out", "{w}/old.tif"], "same file", {}),
    ("predict-out-is-dir", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/adir"], "folder", {}),
    ("predict-out-under-file", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/afile/o.tif"],
     "afile", {}),
    ("predict-right-out-under-file", P + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/old.tif",
                                          "--right-out", "{w}/afile/r.tif"], "afile", {}),
    ("predict-batch-dup-stems", P + ["--batch", "{w}/dup.txt", "--out-dir", "{w}/batch_out"], "stem", {}),
    ("predict-batch-bad-line", P + ["--batch", "{w}/pairs.txt", "--out-dir", "{w}/batch_out"], "pairs.txt:2", {}),
    ("predict-batch-empty", P + ["--batch", "{w}/scenes", "--out-dir", "{w}/batch_out"], "no pairs", {}),
    ("predict-batch-binary-list", P + ["--batch", "{w}/L.tif", "--out-dir", "{w}/batch_out"],
     "L.tif: not a readable text list", {}),
    ("predict-batch-with-out", P + ["--batch", "{w}/pairs.txt", "--out", "{w}/o.tif"], "--out-dir", {}),
    ("eval-json-under-file", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--json-out", "{w}/afile/r.json"],
     "afile", {}),
    ("eval-json-is-dir", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--json-out", "{w}/adir"], "folder", {}),
    ("eval-save-pred-is-file", ["eval", *TINY, "--dataset", "synth:rural:1:0?size=32", "--save-pred", "{w}/afile"],
     "afile", {}),
    ("convert-out-is-file", ["convert", "hmsmnet_tiny", "--src", "{w}/tiny.pth", "--disp-range", "-16", "16",
                             "--normalization", "image", "--out", "{w}/afile"], "afile", {}),
    ("stats-out-under-file", ["stats", "synth:rural:1:0?size=32", "--out", "{w}/afile/s.json", "--quiet"],
     "afile", {}),
    ("synth-out-is-file", ["synth", "--n", "1", "--size", "32", "--out", "{w}/afile"], "afile", {}),
    # -- plugins -----------------------------------------------------------------------------------
    ("plugins-strict-failure", ["models"], "exiter", {"RSADAPT_STRICT_PLUGINS": "1", "__site__": "exit"}),
    ("plugins-strict-duplicate", ["models"], "hmsmnet_lite", {"RSADAPT_STRICT_PLUGINS": "1", "__site__": "dup"}),
    # -- adapt, recommend, study, stats, inspect, datasets, eval, models (issue 24: every verb) ---------
    ("adapt-unknown-teacher", ["adapt", "--dataset", "list:{w}/pairs_ok.txt", "--model", "hmsmnet_lite.synth",
                               "--teacher", "nosuch.tag", "--out", "{w}/ad", "--quiet"], "nosuch.tag", {}),
    ("adapt-teacher-narrow-range", ["adapt", "--dataset", "list:{w}/pairs_ok.txt", "--model", "hmsmnet_lite.synth",
                                    "--teacher", "local-dir:{w}/m_narrow", "--out", "{w}/ad", "--quiet"],
     "does not cover the student", {}),
    ("adapt-missing-dataset", ["adapt", "--dataset", "us3d:{w}/nowhere", "--out", "{w}/ad", "--quiet"], "nowhere", {}),
    ("adapt-out-is-file", ["adapt", "--dataset", "list:{w}/pairs_ok.txt", "--out", "{w}/afile", "--quiet"], "afile", {}),
    ("adapt-real-above-one", ["adapt", "--dataset", "list:{w}/pairs_ok.txt", "--real", "1.5", "--out", "{w}/ad",
                              "--quiet"], "--real", {}),
    ("adapt-resume-nothing", ["adapt", "--dataset", "list:{w}/pairs_ok.txt", "--resume", "--out", "{w}/adir", "--quiet"],
     "holds no adapt run to resume", {}),
    ("recommend-unknown-zoo-tag", ["recommend", "--target", "list:{w}/pairs_ok.txt", "--zoo", "nosuch.tag", "--quiet"],
     "nosuch.tag", {}),
    ("recommend-missing-target", ["recommend", "--target", "us3d:{w}/nowhere", "--zoo", "--quiet"], "nowhere", {}),
    ("recommend-zero-pairs", ["recommend", "--target", "list:{w}/pairs_ok.txt", "--zoo", "--max-pairs", "0", "--quiet"],
     "max-pairs", {}),
    ("recommend-bad-weight-group", ["recommend", "--target", "list:{w}/pairs_ok.txt", "--candidates",
                                    "synth:rural:1:0?size=32", "--weights", "colour=1", "--quiet"], "colour", {}),
    ("study-missing-config", ["study", "--config", "{w}/nope.json", "--out", "{w}/study_out"], "nope.json", {}),
    ("stats-missing-folder", ["stats", "us3d:{w}/nowhere"], "nowhere", {}),
    ("inspect-missing-folder", ["inspect", "us3d:{w}/nowhere"], "nowhere", {}),
    ("eval-missing-dataset", ["eval", "--model", "hmsmnet_lite.synth", "--dataset", "us3d:{w}/nowhere", "--quiet"],
     "nowhere", {}),
    ("eval-unknown-model", ["eval", "--model", "nosuch.tag", "--dataset", "list:{w}/pairs_ok.txt", "--quiet"],
     "nosuch.tag", {}),
    ("demo-unknown-model", ["demo", "--model", "nosuch.tag", "--out", "{w}/demo_out", "--quick", "--quiet"],
     "nosuch.tag", {}),
    ("demo-out-is-file", ["demo", "--out", "{w}/afile", "--quick", "--quiet"], "afile", {}),
    ("predict-teacherless-range-too-wide", P[:3] + ["--left", "{w}/L.tif", "--right", "{w}/R.tif", "--out", "{w}/o.tif",
                                                   "--model", "hmsmnet_tiny", "--disp-range", "-500", "500",
                                                   "--normalization", "image", "--quiet"], "-500", {}),
]

PLUGIN_SOURCES = {
    "exit": ("exiter", "exiter", "import sys\nsys.exit(3)\n"),
    "dup": ("aaa_dup", "aaa", "from rsadapt import hookimpl\n\n@hookimpl\ndef rsadapt_register_models(registry):\n"
                             "    registry.register('hmsmnet_lite', 'aaa_dup:f')\n"),
}


def _install_site(tmp_path: Path, kind: str) -> Path:
    from plugin_site import plugin_site

    return plugin_site(tmp_path, *PLUGIN_SOURCES[kind])


def test_the_table_is_large_and_covers_every_verb():
    assert len(CASES) >= 60 and len({c[0] for c in CASES}) == len(CASES)
    verbs = {c[1][0] for c in CASES}
    assert {"predict", "eval", "metrics", "train", "convert", "zoo", "stats", "synth", "inspect", "study",
            "models"} <= verbs


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, workspace, capsys, monkeypatch, tmp_path):
    name, argv, fragment, env = case
    env = dict(env)
    site_kind = env.pop("__site__", None)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    if site_kind:
        from rsadapt import plugins

        monkeypatch.syspath_prepend(str(_install_site(tmp_path, site_kind)))
        monkeypatch.setattr(plugins, "_host", None)  # a fresh host that sees the extra package
    argv = [a.replace("{w}", str(workspace)) for a in argv]
    before = _snapshot(workspace)
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse errors exit through SystemExit(2) with their one line
        rc = exc.code
    finally:
        if site_kind:
            from rsadapt import plugins

            plugins._host = None
    captured = capsys.readouterr()
    err = captured.err
    assert rc == 2, (name, rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rsadapt: error:"), (name, err)
    assert "Traceback" not in err and fragment in lines[0], (name, err)
    after = _snapshot(workspace)
    assert after == before, (name, sorted(set(after) ^ set(before)))
