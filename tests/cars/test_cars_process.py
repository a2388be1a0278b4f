"""How the rsadapt method lives inside CARS: registered by ``import cars`` without importing torch, pickled into
tasks without its model, the model loaded once per process on first use (never downloaded), torch threads set;
and every bad value of its configuration one line naming the key."""
from __future__ import annotations

import json
import pickle
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("cars.core", reason="CARS is not installed in this venv: `make test-cars` runs these tests")

from tilekit import MODEL, grids, pair, tile  # noqa: E402

from rsadapt_cars import runtime  # noqa: E402
from rsadapt_cars.method import RsadaptMethod  # noqa: E402
from rsadapt_cars.options import OptionError, check_options  # noqa: E402


def python(code: str, *, timeout: float = 300) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_import_cars_registers_the_method_without_torch_or_a_model():
    out = python("""
        import sys
        import cars
        from cars.applications.dense_matching.methods.abstract_dense_matching_method import (
            AbstractDenseMatchingMethod as A)
        import rsadapt_cars.runtime as runtime
        print(A.available_methods["rsadapt"].__module__, "torch" in sys.modules, "rsadapt" in sys.modules,
              len(runtime._MODELS))
    """)
    assert out.split() == ["rsadapt_cars.method", "False", "False", "0"]


def test_a_cars_without_the_plugin_api_still_imports():
    # CARS < 1.3 had no dense-matching method classes: the entry point must not break `import cars` there
    out = python("""
        import logging, sys
        logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(message)s")
        sys.modules["cars.applications.dense_matching.methods.abstract_dense_matching_method"] = None
        import rsadapt_cars.plugin
        print("imported", hasattr(rsadapt_cars.plugin, "method"))
    """)
    assert "the rsadapt dense-matching method is not available" in out and "imported False" in out


def test_the_method_pickles_without_its_model_and_loads_it_once_per_process(tmp_path):
    method = RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1, "lr_check": False, "margin": 0})
    left, right = pair(4)
    args = (tile(left, disp_range=(-10, 10)), tile(right, disp_range=(-10, 10)), grids(tmp_path, -10, 10))
    first = method.run(*args)
    blob = pickle.dumps(method)
    # the weights (702 KB of float16) never travel with the task: only the configuration does
    assert len(blob) < 20_000 and b"safetensors" not in blob
    key = runtime.model_key(MODEL, None, None, "cpu")
    loads = runtime.LOADS[key]
    again = pickle.loads(blob).run(*args)
    assert runtime.LOADS[key] == loads  # the unpickled copy reuses this process's model
    assert (again["disp"].fillna(-1) == first["disp"].fillna(-1)).all()
    # a fresh process (a restarted CARS worker): the model is loaded on the first tile, once for two tiles
    task = tmp_path / "task.pkl"
    task.write_bytes(pickle.dumps((method, args)))
    out = python(f"""
        import json, pickle, sys
        import numpy as np
        method, args = pickle.loads(open({str(task)!r}, "rb").read())
        import rsadapt_cars.runtime as runtime
        before = ["torch" in sys.modules, len(runtime._MODELS)]
        a = method.run(*args)
        b = method.run(*args)
        import torch
        print(json.dumps({{"before": before, "loads": sum(runtime.LOADS.values()), "threads": torch.get_num_threads(),
                          "median": float(np.nanmedian(a["disp"].values)),
                          "same": bool((a["disp"].fillna(0) == b["disp"].fillna(0)).all())}}))
    """)
    there = json.loads(out.strip().splitlines()[-1])
    assert there["before"] == [False, 0]  # unpickling the task loads nothing
    assert there["loads"] == 1 and there["threads"] == 1 and there["same"]
    assert abs(there["median"] - 4) < 0.5


def test_the_model_is_read_from_disk_never_downloaded(tmp_path):
    # any socket the load would open fails: the zoo model still loads and verifies its weights
    out = python(f"""
        import socket
        def refuse(*a, **k):
            raise OSError("network access attempted")
        socket.socket.connect = socket.socket.connect_ex = refuse
        socket.create_connection = socket.getaddrinfo = refuse
        import rsadapt_cars.runtime as runtime
        model = runtime.get_model({MODEL!r})
        print(model.disp_range, model.in_chans)
    """)
    assert out.strip() == "(-48, 48) 3"


def test_threads_follow_the_configuration():
    import torch

    before = torch.get_num_threads()
    try:
        RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 2}).model()
        assert torch.get_num_threads() == 2
        RsadaptMethod({"method": "rsadapt", "model": MODEL, "threads": 1}).model()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


BAD = [
    ({"model": "hmsmnet_lite.nope"}, r"dense_matching.model='hmsmnet_lite.nope' \(method rsadapt\): unknown zoo tag "
                                     r"'hmsmnet_lite.nope'; available for hmsmnet_lite: .*hmsmnet_lite.us3d"),
    ({"model": "hmsmnet_lite"}, r"dense_matching.model='hmsmnet_lite' .*an architecture without weights"),
    ({"model": "local-dir:/nonexistent/model"}, r"dense_matching.model='local-dir:/nonexistent/model' .*no card.json"),
    ({"model": ""}, r"dense_matching.model='' .*name a zoo tag"),
    ({"device": "tpu"}, r"dense_matching.device='tpu' .*not a device name"),
    ({"device": "cuda:7"}, r"dense_matching.device='cuda:7' .*(no CUDA GPU|has \d+ CUDA GPU)"),
    ({"tta": "valign,zoom"}, r"dense_matching.tta='valign,zoom' .*unknown step\(s\) zoom"),
    ({"tile_size": 8}, r"dense_matching.tile_size=8 .*'auto' or a whole number of pixels in \[16, 20000\]"),
    ({"tile_size": "big"}, r"dense_matching.tile_size='big'"),
    ({"margin": -1}, r"dense_matching.margin=-1 .*'auto'"),
    ({"threads": 0}, r"dense_matching.threads=0 .*>= 1"),
    ({"lr_check": "yes"}, r"dense_matching.lr_check='yes' .*true or false"),
    ({"bands": ["b0", "b0"]}, r"dense_matching.bands=\['b0', 'b0'\] .*distinct"),
    ({"bands": ["b0", "b1", "b2", "b3"]}, r"dense_matching.bands=.* 4 bands but hmsmnet_lite.us3d takes 3"),
    ({"bands": ["b0", "b1"]}, r"dense_matching.bands=\['b0', 'b1'\] .*cannot be replicated .*band_mode: refit"),
    ({"band_mode": "copy"}, r"dense_matching.band_mode='copy' .*replicate, refit"),
    ({"bit_depth": 0}, r"dense_matching.bit_depth=0"),
    ({"performance_map_method": "entropy"}, r"dense_matching.performance_map_method='entropy' .*risk, intervals"),
    ({"loader_conf": "census.json"}, r"dense_matching.loader_conf='census.json' .*Pandora configuration"),
]


@pytest.mark.parametrize("conf, message", BAD, ids=[next(iter(c)) + "=" + repr(next(iter(c.values()))) for c, _ in BAD])
def test_a_bad_value_is_one_line_naming_the_key(conf, message):
    with pytest.raises(OptionError, match=message) as info:
        check_options({"method": "rsadapt", **conf})
    assert "\n" not in str(info.value)


def test_defaults_and_what_cars_injects_are_accepted():
    used, info = check_options({"method": "rsadapt", "performance_map_method": ["risk", "intervals"],
                                "confidence_filtering": {"use_bounds_intervals": False}, "generate_ambiguity": True,
                                "min_epi_tile_size": 300})
    assert used["model"] == "hmsmnet_lite.us3d" and info.disp_range == (-48, 48) and info.in_chans == 3
    assert used["performance_map_method"] == ["risk", "intervals"] and used["generate_ambiguity"] is True
    # the performance map is declared empty all the same
    method = RsadaptMethod({"method": "rsadapt", "performance_map_method": ["risk", "intervals"]})
    assert method.get_performance_map_parameters()["performance_map_method"] == []
    assert method.get_method() == "rsadapt" and method.used_config["required_bands"] == ["b0"]


def test_docs_cars_md_shows_a_valid_configuration_and_every_option():
    import re
    from pathlib import Path

    import yaml

    from rsadapt_cars.options import DEFAULTS

    text = (Path(__file__).resolve().parents[2] / "docs" / "cars.md").read_text()
    blocks = [yaml.safe_load(b) for b in re.findall(r"```yaml\n(.*?)```", text, re.S)]
    confs = [b for b in blocks if "surface_modeling" in b]
    assert confs, "docs/cars.md shows no CARS configuration"
    dense = confs[0]["surface_modeling"]["applications"]["all"]["dense_matching"]
    used, info = check_options(dense)
    assert used["method"] == "rsadapt" and info.name == dense["model"]
    # the option table documents the user's keys (the others are CARS's own, set by CARS)
    documented = set(re.findall(r"^\| `([a-z_]+)` \|", text, re.M))
    cars_set = {"method", "generate_ambiguity", "performance_map_method", "confidence_filtering", "loader_conf"}
    assert documented == set(DEFAULTS) - cars_set
    for key in documented:
        default = DEFAULTS[key]
        shown = "null" if default is None else str(default).lower() if isinstance(default, bool) else str(default)
        assert f"| `{key}` | `{shown}` |" in text, f"docs/cars.md: {key}'s default is not {shown}"
