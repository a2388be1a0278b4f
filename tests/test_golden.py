"""Fidelity: with the weights of ``../shared/reference/README.md`` each plugin reproduces the authors'
own output on a real US3D crop (mean |Δ| < 1e-3 px, 99th percentile < 1e-2 px).

Settings (README): CFNet built with ``maxdisp=192``, first (finest) eval output = ``cfnet`` with
``disp_range=(0, 192)``. PASMnet ``max_disp=0`` (d ≥ 0, no upper bound) on a 256 px wide input =
``pasmnet`` with ``disp_range=(0, 256)`` (every stage band then spans the whole row), the valid-mask
clean-up left out as in the reference (``valid_closing=False``).
"""
from __future__ import annotations

import pytest
import torch
from conftest import REFERENCE, require
from reference_weights import disparity_error, recipe_state_dict

import rsadapt
from rsadapt.cli.main import main
from rsadapt.convert import convert_checkpoint

MEAN_TOL, P99_TOL = 1e-3, 1e-2
SETTINGS = {
    "cfnet": {"disp_range": (0, 192)},
    "pasmnet": {"disp_range": (0, 256), "valid_closing": False},
}


@pytest.fixture(autouse=True)
def one_thread():
    """The references were made with one thread; one thread here too (and no oversubscription)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def golden(arch: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(require(REFERENCE / f"golden_{arch}.safetensors")))


def reference_model(arch: str):
    model = rsadapt.create_model(arch, **SETTINGS[arch])
    state = recipe_state_dict(require(REFERENCE / f"{arch}_state_dict_shapes.json"))
    model.load_state_dict(state, strict=True)
    return model.eval()


@pytest.mark.parametrize("arch", sorted(SETTINGS))
def test_golden_output(arch):
    data = golden(arch)
    model = reference_model(arch)
    with torch.inference_mode():
        pred = model(data["left"], data["right"]).disparity
    mean, p99, worst = disparity_error(pred, data["disparity"])
    assert mean < MEAN_TOL and p99 < P99_TOL, f"{arch}: mean {mean:.2e} px, p99 {p99:.2e} px, max {worst:.3f} px"
    # the reference is not trivial: a real spread of disparities
    assert float(data["disparity"].std()) > 1.0


def test_signed_extensions_reduce_to_the_original_for_zero_based_ranges():
    from rsadapt_cfnet.model import stage_clamp
    from rsadapt_pasmnet.attention import stage_band

    for maxdisp in (64, 192, 256):
        for scale in (4, 2):  # CFNet clamps each cascade stage to [0, maxdisp] in its own pixels
            assert stage_clamp((0, maxdisp), scale) == (0, maxdisp)
        for scale in (16, 8, 4):  # PASMnet keeps 0 ≤ d_s < max_disp // s
            assert stage_band((0, maxdisp), scale) == (0, maxdisp // scale)
    # max_disp=0 ("no bound") on a W px wide input: every stage band covers all W/s − 1 disparities
    assert all(stage_band((0, 256), s)[1] >= 256 // s for s in (16, 8, 4))


def _authors_checkpoint(arch: str, path, wrapper: str):
    """A checkpoint as the authors' scripts save it, holding the README weights."""
    state = recipe_state_dict(require(REFERENCE / f"{arch}_state_dict_shapes.json"))
    if wrapper == "model":  # DataParallel module saved as {"model": …} (CFNet's training script)
        torch.save({"epoch": 1, "model": {f"module.{k}": v for k, v in state.items()}}, path)
    else:
        torch.save({"state_dict": state}, path)
    return path


@pytest.mark.parametrize("wrapper", ["model", "state_dict"])
def test_cli_convert_of_authors_cfnet_checkpoint_gives_golden_output(tmp_path, wrapper):
    data = golden("cfnet")
    src = _authors_checkpoint("cfnet", tmp_path / "cfnet.ckpt", wrapper)
    out = tmp_path / "converted"
    assert main(["convert", "cfnet", "--src", str(src), "--disp-range", "0", "192", "--normalization", "none",
                 "--out", str(out)]) == 0
    model = rsadapt.create_model(f"local-dir:{out}", pretrained=True).eval()
    assert model.disp_range == (0, 192)
    with torch.inference_mode():
        pred = model(data["left"], data["right"]).disparity
    mean, p99, worst = disparity_error(pred, data["disparity"])
    assert mean < MEAN_TOL and p99 < P99_TOL, f"mean {mean:.2e} px, p99 {p99:.2e} px, max {worst:.3f} px"


def test_convert_of_authors_pasmnet_checkpoint_gives_golden_output(tmp_path):
    data = golden("pasmnet")
    src = _authors_checkpoint("pasmnet", tmp_path / "pasmnet.pth", "state_dict")
    out = convert_checkpoint("pasmnet", src, tmp_path / "converted", disp_range=(0, 256), normalization="none",
                             valid_closing=False)
    model = rsadapt.create_model(f"local-dir:{out}", pretrained=True).eval()
    assert model.card.arch_kwargs == {"valid_closing": False}
    with torch.inference_mode():
        pred = model(data["left"], data["right"]).disparity
    mean, p99, worst = disparity_error(pred, data["disparity"])
    assert mean < MEAN_TOL and p99 < P99_TOL, f"mean {mean:.2e} px, p99 {p99:.2e} px, max {worst:.3f} px"
