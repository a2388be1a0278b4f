"""Property-based fuzzing (hypothesis) of the readers and parsers (issue 12): mutated and random bytes give
a valid read or a clean :class:`RsadaptError` — never another exception, a hang (per-example deadline) or an
allocation beyond a bound (traced peak, :data:`ALLOC_BOUND`).

CI runs a bounded number of examples per target (``RSADAPT_FUZZ_EXAMPLES``, default 30); ``make fuzz``
runs many more."""
from __future__ import annotations

import atexit
import io
import json
import os
import shutil
import string
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rsadapt.errors import RsadaptError  # noqa: E402

# tifffile's complaints about a mutated file arrive as RuntimeWarnings naming it: expected here
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

EXAMPLES = int(os.environ.get("RSADAPT_FUZZ_EXAMPLES", "30"))
FUZZ = settings(max_examples=EXAMPLES, deadline=5000, derandomize=os.environ.get("RSADAPT_FUZZ_RANDOM") != "1",
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], database=None)
ALLOC_BOUND = 64 * 2 ** 20  # no input here is over a few KB: nothing may allocate more than 64 MiB for it
SCRATCH = Path(tempfile.mkdtemp(prefix="rsadapt-fuzz-"))
atexit.register(shutil.rmtree, SCRATCH, ignore_errors=True)


def _seed_files() -> dict[str, bytes]:
    """Small valid files of every format, the starting points of the mutations."""
    import tifffile

    from rsadapt.io import write_kitti_png, write_pfm, write_png

    rng = np.random.default_rng(0)
    img = (rng.random((12, 16, 3)) * 255).astype(np.uint8)
    disp = rng.uniform(-4, 4, (12, 16)).astype(np.float32)
    seeds = {}
    for name, kwargs, data in (("plain.tif", {}, img), ("zlib.tif", {"compression": "zlib"}, img),
                               ("tiled.tif", {"tile": (16, 16), "compression": "zlib"}, img),
                               ("float.tif", {}, disp), ("planar.tif", {"planarconfig": "separate", "photometric": "rgb"},
                                                         np.moveaxis(img, 2, 0).copy())):
        buf = io.BytesIO()
        tifffile.imwrite(buf, data, **kwargs)
        seeds[name] = buf.getvalue()
    for name, writer, data in (("img.png", write_png, img), ("disp.png", write_kitti_png, np.abs(disp) + 1),
                               ("disp.pfm", write_pfm, disp), ("rgb.pfm", write_pfm, img.astype(np.float32))):
        path = SCRATCH / f"seed-{name}"
        writer(path, data)
        seeds[name] = path.read_bytes()
    return seeds


SEEDS = _seed_files()


@st.composite
def mutated(draw, names):
    """A seed file with a few bytes overwritten (header fields included), maybe cut or extended."""
    name = draw(st.sampled_from(names))
    data = bytearray(SEEDS[name])
    for _ in range(draw(st.integers(0, 8))):
        pos = draw(st.integers(0, len(data) - 1))
        if draw(st.booleans()):  # a random byte anywhere
            data[pos] = draw(st.integers(0, 255))
        else:  # a large little-endian integer, the way a header field (size, offset, count) goes wrong
            value = draw(st.sampled_from([0, 1, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 50000]))
            data[pos:pos + 4] = value.to_bytes(4, "little")
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    if draw(st.integers(0, 4)) == 0:
        data += draw(st.binary(max_size=64))
    return name, bytes(data)


def _write(name: str, data: bytes) -> Path:
    path = SCRATCH / f"case{Path(name).suffix}"
    path.write_bytes(data)
    return path


def _bounded(fn, *args):
    """Run ``fn``: a value or an RsadaptError; the traced allocation peak stays below the bound."""
    tracemalloc.start()
    try:
        try:
            return fn(*args)
        except RsadaptError as exc:
            assert "\n" not in str(exc), f"multi-line error: {exc!r}"
            return exc
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < ALLOC_BOUND, f"{getattr(fn, '__name__', fn)} allocated {peak / 2 ** 20:.0f} MiB"


def _read_window(path):
    from rsadapt.io import open_raster

    with open_raster(path) as r:
        h, w = r.shape[:2]
        return r.read_window(0, min(h, 8), 0, min(w, 8))


READERS = ("read_image", "image_info", "read_disparity", "raster")


def _readers():
    from rsadapt import io as rio

    return {"read_image": rio.read_image, "image_info": rio.image_info, "read_disparity": rio.read_disparity,
            "raster": _read_window}


TIFFS = [n for n in SEEDS if n.endswith(".tif")]


@FUZZ
@given(case=mutated(TIFFS), reader=st.sampled_from(READERS))
def test_fuzz_tiff_readers(case, reader):
    _bounded(_readers()[reader], _write(*case))


@FUZZ
@given(case=mutated(["disp.pfm", "rgb.pfm"]), reader=st.sampled_from(READERS[:3]))
def test_fuzz_pfm_reader(case, reader):
    _bounded(_readers()[reader], _write(*case))


@FUZZ
@given(case=mutated(["img.png", "disp.png"]), reader=st.sampled_from(READERS))
def test_fuzz_png_readers(case, reader):
    _bounded(_readers()[reader], _write(*case))


@FUZZ
@given(data=st.binary(max_size=512), suffix=st.sampled_from([".tif", ".png", ".pfm", ".npy", ".npz"]),
       reader=st.sampled_from(READERS))
def test_fuzz_random_bytes_in_every_format(data, suffix, reader):
    _bounded(_readers()[reader], _write(f"x{suffix}", data))


# -- cards, configs, spec strings --------------------------------------------------------------------------
JSON_LEAVES = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 12, 10 ** 12),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12))
JSON_VALUES = st.recursive(JSON_LEAVES, lambda c: st.one_of(st.lists(c, max_size=4),
                                                            st.dictionaries(st.text(max_size=8), c, max_size=4)),
                           max_leaves=12)
CARD = json.loads((Path(__file__).resolve().parents[1] / "zoo" / "hmsmnet_lite.synth" / "card.json").read_text())


@st.composite
def mutated_json_object(draw, base: dict):
    """``base`` with some (nested) keys replaced by random JSON values, or deleted, or new keys added."""
    doc = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 4))):
        node = doc
        while isinstance(node, dict) and node and draw(st.booleans()):
            key = draw(st.sampled_from(sorted(node)))
            if not isinstance(node[key], dict):
                break
            node = node[key]
        if not isinstance(node, dict):
            continue
        action = draw(st.integers(0, 2))
        keys = sorted(node)
        if action == 0 and keys:
            node[draw(st.sampled_from(keys))] = draw(JSON_VALUES)
        elif action == 1 and keys:
            del node[draw(st.sampled_from(keys))]
        else:
            node[draw(st.text(max_size=8))] = draw(JSON_VALUES)
    return doc


@FUZZ
@given(doc=mutated_json_object(CARD))
def test_fuzz_model_card_parser(doc):
    from rsadapt.card import ModelCard

    text = json.dumps(doc, allow_nan=True)
    out = _bounded(lambda: ModelCard.from_json(text, where="card.json"))
    if not isinstance(out, RsadaptError):
        assert out.to_json()  # a card that parses can be written back (finite, JSON-clean)


@FUZZ
@given(text=st.text(max_size=200))
def test_fuzz_model_card_text(text):
    from rsadapt.card import ModelCard

    _bounded(lambda: ModelCard.from_json(text, where="card.json"))


BASE_CONFIG = {"model": {"arch": "hmsmnet_tiny"}, "data": {"train": "synth:rural:2", "crop": [32, 32]},
               "optim": {"preset": "custom", "lr": 1e-3, "betas": [0.9, 0.99]}, "epochs": 2,
               "adapter": {"disp_range": [-16, 16]}, "early_stop": {"patience": 1}}


@FUZZ
@given(doc=mutated_json_object(BASE_CONFIG), overrides=st.lists(st.text(max_size=20), max_size=3))
def test_fuzz_config_validation(doc, overrides):
    from rsadapt.train.config import config_hash, resolve_config

    out = _bounded(lambda: resolve_config(doc, overrides))
    if not isinstance(out, RsadaptError):
        config_hash(out)  # a config that validates is finite and hashable (the run identifies itself by it)


@FUZZ
@given(data=st.binary(max_size=300))
def test_fuzz_config_file_bytes(data):
    from rsadapt.train.config import load_config_file

    path = SCRATCH / "config.json"
    path.write_bytes(data)
    _bounded(load_config_file, path)


KINDS = ["folder", "list", "us3d", "kitti", "middlebury", "sceneflow", "whu", "nosuchkind", "US3D", ""]
SPEC_TEXT = st.text(alphabet=string.ascii_letters + string.digits + ":/?&=.%_-+ ", max_size=30)


@FUZZ
@given(kind=st.sampled_from(KINDS), location=SPEC_TEXT, query=SPEC_TEXT)
def test_fuzz_dataset_specs(kind, location, query):
    """File-backed kinds on locations that do not exist, with random options: a clean error every time."""
    from rsadapt.api import load_dataset

    spec = f"{kind}:{SCRATCH / 'no-such-root' / location.replace('?', '')}?{query}"
    out = _bounded(load_dataset, spec)
    assert isinstance(out, RsadaptError), spec


@FUZZ
@given(text=st.text(max_size=60))
def test_fuzz_spec_parser(text):
    from rsadapt.data.spec import parse_spec

    _bounded(parse_spec, text)
