"""Deployment export: a model as one ONNX graph from raw band values to disparity in pixels.

The graph is :class:`ExportGraph`: ``(left, right)`` float32 B×C×H×W raw DN (as ``rsadapt predict`` reads
them) → ``disparity`` float32 B×1×H×W (left view, signed, full-resolution pixels) and ``valid`` bool
B×1×H×W (the left pixel holds data: some band non-zero, all bands finite, not all bands the card's
nodata). Inside: non-finite pixels are zeroed as the tiler does, then the card's normalisation, the
signed-range strategy and the network — exactly :class:`rsadapt.adapter.SatelliteModel`'s forward on
one whole image (no tiling: a caller tiles big scenes itself).

Export goes through ``torch.export`` and PyTorch's ONNX exporter (``dynamo=True``; the TorchScript-based
one cannot take ``unfold`` with unknown sizes, which every cost volume here uses). Where the plain path
cannot go, this module steps in without touching the networks:

- ``aten.cummax`` / ``aten.cummin`` (PASMNet's fill of invalid pixels) have no ONNX kernel: they are
  translated into a log-depth scan of ``Pad``/``Slice``/``Where`` (:data:`TRANSLATIONS`; the same scan in
  torch is :func:`cumulative_extreme`), same values and the same indices (ties → the later index);
- the networks' CPU fast paths call oneDNN kernels directly, which have no fake-tensor kernel: tracing
  runs with autograd on and oneDNN reported unavailable, so the portable path is what gets exported;
- one eager run precedes tracing, so caches filled on first use hold real tensors, not tracing's fakes.

Dynamic height and width are asked for where a network's Python code keeps sizes symbolic; a network
that branches on its size in Python (:data:`FIXED_SIZE`: all four shipped ones) is exported at the
fixed ``--size`` and onnxruntime then refuses any other size with an "invalid dimensions" error.
"""
from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .errors import RsadaptError

FORMATS = ("onnx", "torchscript")
OPSET = 18
INPUT_NAMES = ("left", "right")
OUTPUT_NAMES = ("disparity", "valid")
# The longest row a dynamic graph's cumulative scans cover (2**16 columns at the scale they run on).
MAX_SCAN_STEPS = 16
# Free space kept beyond the file's size when writing an export (the folder's other writers, metadata).
FREE_SPACE_MARGIN = 1 << 20
# Float32 copies of the raw example pair alive at once while it is made and run through the graph: the pair,
# example_inputs' noise / interpolation temporaries, the graph's zeroed and normalised copies (a lower
# bound: the network's activations come on top).
PAIR_COPIES = 4


class ExportGraph(nn.Module):
    """Raw left/right B×C×H×W → (disparity B×1×H×W float32, valid B×1×H×W bool)."""

    def __init__(self, model: nn.Module, nodata: float | None = None) -> None:
        super().__init__()
        self.model = model
        self.nodata = float(nodata) if nodata is not None and math.isfinite(float(nodata)) and float(nodata) != 0 \
            else None

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        left, right = zero_nonfinite(left.float()), zero_nonfinite(right.float())
        disparity = self.model(left, right).disparity
        valid = (left != 0).any(dim=1, keepdim=True)
        if self.nodata is not None:
            valid = valid & ~(left == self.nodata).all(dim=1, keepdim=True)
        return disparity, valid


def zero_nonfinite(image: torch.Tensor) -> torch.Tensor:
    """Every pixel with a NaN / Inf band set to 0 in all bands (it is nodata; see rsadapt.predict)."""
    bad = ~torch.isfinite(image).all(dim=1, keepdim=True)
    return torch.where(bad, torch.zeros_like(image), image)


# --- cummax / cummin without an ONNX kernel --------------------------------------------------------------
def cumulative_extreme(x: torch.Tensor, dim: int, largest: bool, steps: int | None = None):
    """(values, indices) of ``torch.cummax`` (``largest``) or ``torch.cummin`` along ``dim``, as a
    Hillis–Steele scan: after step k each position holds the extreme of the 2**k positions ending at it.
    Combining an earlier segment with a later one keeps the later on ties, as torch does. ``steps``
    defaults to ⌈log2 n⌉ for a known length, else :data:`MAX_SCAN_STEPS`."""
    x = x.movedim(dim, -1)
    n = x.shape[-1]
    if steps is None:
        steps = max(math.ceil(math.log2(n)), 0) if isinstance(n, int) and n > 0 else MAX_SCAN_STEPS
    values = x
    position = torch.arange(n, device=x.device)
    indices = position.expand_as(x)
    for k in range(steps):
        shift = 2 ** k
        earlier_v = torch.nn.functional.pad(values, (shift, 0))[..., :n]
        earlier_i = torch.nn.functional.pad(indices, (shift, 0))[..., :n]
        better = values >= earlier_v if largest else values <= earlier_v
        keep = better | (position < shift)  # nothing 2**k positions earlier: keep what is there
        values = torch.where(keep, values, earlier_v)
        indices = torch.where(keep, indices, earlier_i)
    return values.movedim(-1, dim), indices.movedim(-1, dim)


def _onnx_cumulative(x, dim: int, largest: bool):
    """ONNX translation of ``aten.cummax`` / ``aten.cummin``: :func:`cumulative_extreme`'s scan in ONNX
    ops (Pad, Slice, Where), along the last axis."""
    from onnxscript import opset18 as op

    rank = len(x.shape) if x.shape is not None else None
    if rank is None or dim not in (-1, rank - 1):
        raise RsadaptError(f"export: cummax/cummin along axis {dim} of a rank-{rank} tensor is not supported "
                           f"(only the last axis)")
    length = x.shape[-1]
    steps = max(math.ceil(math.log2(length)), 0) if isinstance(length, int) and length > 0 else MAX_SCAN_STEPS
    n = op.Shape(x, start=-1)
    position = op.Range(op.Constant(value_int=0), op.Squeeze(n), op.Constant(value_int=1))
    indices = op.Expand(position, op.Shape(x))
    values = x
    zero, last = op.Constant(value_ints=[0]), op.Constant(value_ints=[-1])
    for k in range(steps):
        shift = 2 ** k
        pads = op.Constant(value_ints=[0] * (rank - 1) + [shift] + [0] * rank)
        earlier_v = op.Slice(op.Pad(values, pads), zero, n, last)
        earlier_i = op.Slice(op.Pad(indices, pads), zero, n, last)
        better = op.GreaterOrEqual(values, earlier_v) if largest else op.LessOrEqual(values, earlier_v)
        keep = op.Or(better, op.Less(position, op.Constant(value_int=shift)))
        values = op.Where(keep, values, earlier_v)
        indices = op.Where(keep, indices, earlier_i)
    return values, indices


def _onnx_cummax(x, dim: int):
    return _onnx_cumulative(x, dim, largest=True)


def _onnx_cummin(x, dim: int):
    return _onnx_cumulative(x, dim, largest=False)


TRANSLATIONS = {torch.ops.aten.cummax.default: _onnx_cummax, torch.ops.aten.cummin.default: _onnx_cummin}


@contextlib.contextmanager
def _tracing_backend():
    """oneDNN off while tracing: its convolutions have no fake-tensor (meta) kernel. PyTorch's switch is
    enough — the networks' CPU fast paths follow it (:mod:`rsadapt.nn.fastpath`) and take their portable
    path (plain ``F.conv*``)."""
    with torch.backends.mkldnn.flags(enabled=False):
        yield


@contextlib.contextmanager
def _quiet_exporter():
    """Warnings and the log lines of torch / onnxscript (torch.onnx's "torchvision is not installed"
    notes, dynamo's traceback of a pinned size, oneDNN's TF32 note) kept off stderr while exporting: what
    matters reaches the user as the export's result or as its one-line error."""
    names = ["torch", "onnxscript", "onnx_ir", "onnx"]
    names += [n for n, lg in logging.root.manager.loggerDict.items()
              if isinstance(lg, logging.Logger) and lg.level != logging.NOTSET
              and n.split(".", 1)[0] in ("torch", "onnxscript", "onnx_ir", "onnx")]
    loggers = [logging.getLogger(n) for n in dict.fromkeys(names)]
    levels = [lg.level for lg in loggers]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for lg in loggers:
            lg.setLevel(logging.CRITICAL + 1)
        try:
            yield
        finally:
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)


def _gib(n: float) -> str:
    return f"{n / 2 ** 30:.1f} GiB"


def _mib(n: float) -> str:
    return f"{n / 2 ** 20:.1f} MiB"


def memory_bytes(model, height: int, width: int) -> int:
    """Lower bound of the memory an export at ``height`` × ``width`` needs: :data:`PAIR_COPIES` float32
    copies of the raw example pair plus the network's finest cost volume (``rsadapt.predict``'s estimate)."""
    from .predict import cost_volume_bytes

    pair = 2 * int(model.card.in_chans) * int(height) * int(width) * 4
    return PAIR_COPIES * pair + cost_volume_bytes(model.disp_range, height, width)


def check_memory(model, height: int, width: int) -> None:
    """Refuse, before any allocation, an export size whose example pair cannot fit in memory
    ($RSADAPT_MEMORY_LIMIT, else the available memory), as ``rsadapt predict`` refuses a tile."""
    from .utils import memory_limit

    need = memory_bytes(model, height, width)
    limit, source = memory_limit()
    if need > limit:
        raise RsadaptError(f"--size {height} {width}: exporting at {height}x{width} needs at least {_gib(need)} "
                           f"(the example pair and the cost volume), more than the {_gib(limit)} limit ({source}); "
                           f"export at a tile size and run big scenes tile by tile")


def refuse_pinned_size(model) -> None:
    """``--dynamic`` for a network known to pin its size (:data:`FIXED_SIZE`): refused before any tracing."""
    reason = FIXED_SIZE.get(_family(model))
    if reason:
        raise RsadaptError(f"{model.arch}: cannot export with dynamic height/width ({reason}); use --static")


def write_export(out: str | Path, data: bytes, *, name=None) -> Path:
    """``data`` into ``out`` through a temp file in its folder (fsynced, then renamed): a full disk or a
    read-only folder leaves an existing ``out`` as it was and no temp file, and is one
    :class:`~rsadapt.utils.OutputError` naming ``name`` (default ``out``). A device without room for the
    file plus :data:`FREE_SPACE_MARGIN` is refused before anything is written."""
    from .utils import OutputError, make_temp_beside, output_error

    out = Path(out)
    name = out if name is None else name
    try:
        free = shutil.disk_usage(out.parent).free
    except OSError:
        free = None
    if free is not None and free < len(data) + FREE_SPACE_MARGIN:
        raise OutputError(f"cannot write export {name}: it takes {_mib(len(data))} and only {_mib(free)} is free "
                          f"on its device")
    tmp = None
    try:
        fd, tmp = make_temp_beside(out)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except OSError as exc:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise output_error(name, exc, "export") from None
    return out


# --- export ---------------------------------------------------------------------------------------------
def example_inputs(model, height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A textured raw pair in the model's band count and value scale (DN of its bit depth, else 8 bit),
    the right view shifted by a few pixels inside the model's range."""
    card = model.card
    bands = int(card.in_chans)
    top = float(2 ** int(card.bit_depth) - 1) if card.bit_depth else 255.0
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, bands, max(height // 4, 2), max(width // 4, 2), generator=gen)
    left = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    left = (0.7 * left + 0.3 * torch.rand(1, bands, height, width, generator=gen)) * top
    dmin, dmax = (int(v) for v in model.disp_range)
    shift = max(min(3, dmax - 1), dmin)
    right = torch.roll(left, -shift, dims=-1)
    return left.contiguous(), right.contiguous()


def _to_onnx(graph: ExportGraph, inputs, dynamic: bool):
    shapes = None
    if dynamic:
        height, width = torch.export.Dim("height", min=8), torch.export.Dim("width", min=8)
        shapes = ({2: height, 3: width}, {2: height, 3: width})
    # Traced with autograd on: the networks' CPU inference fast paths (oneDNN kernels called directly,
    # BN folded into cached weights) are taken only without autograd and cannot be traced.
    # The exporter prints its progress to stdout even with verbose=False: kept off the CLI's JSON line.
    with _tracing_backend(), torch.enable_grad(), contextlib.redirect_stdout(io.StringIO()):
        return torch.onnx.export(graph, inputs, dynamo=True, input_names=list(INPUT_NAMES),
                                 output_names=list(OUTPUT_NAMES), opset_version=OPSET, dynamic_shapes=shapes,
                                 custom_translation_table=TRANSLATIONS, external_data=False, optimize=True,
                                 verbose=False, report=False)


# Families whose Python code pins the input size (each found with `rsadapt export --dynamic` and
# TORCH_LOGS=+dynamic; docs/cli.md): the automatic mode exports them at the fixed size at once instead of
# spending a failed trace. Beyond these, rsadapt.checks.check_stereo_pair returns int(H), int(W), which
# pins the size of every network it checks.
FIXED_SIZE = {
    "cfnet": "it pads to 32 only when the size needs it (a Python branch on the size) and computes its "
             "pyramid-pooling kernels with numpy from the feature size",
    "hmsmnet": "it pads the input and its 3-D volumes to their divisors only when the size needs it and adds "
               "a disparity block when the coarsest level would hold one value (Python branches on the size)",
    "pasmnet": "it keys its cached attention-band masks by the feature width and reads its closing disk's "
               "area as a Python number",
    "gwc_timm": "it pads to its divisor, and the correlation volume its input, only when the size needs it "
                "(Python branches on the size)",
}


def _family(model) -> str:
    from .plugins import get_host

    arch = model.arch
    try:
        return get_host().models.get(arch).family or arch
    except Exception:  # noqa: BLE001 - an unregistered network: its own name
        return arch


def export_onnx(model, out: str | Path, *, height: int, width: int, dynamic: bool | None = None,
                nodata: float | None = None, name=None) -> dict:
    """Write ``out`` (one .onnx file, weights inside) for an adapted ``model``; return what was done.

    ``dynamic``: ``None`` asks for dynamic height/width unless the network's family is known to pin the
    size (:data:`FIXED_SIZE`), falling back to the fixed size when the trace pins it; ``True`` fails
    instead of falling back (at once, before tracing, for a family known to pin it); ``False`` exports
    the fixed size. The size is refused first when its example pair cannot fit in memory
    (:func:`check_memory`); the file is written by :func:`write_export` (errors name ``name``)."""
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ModuleNotFoundError as exc:
        raise RsadaptError(f"export --format onnx needs the {exc.name!r} package: pip install 'rsadapt[onnx]' "
                           f"(onnx, onnxscript, onnxruntime)") from None
    if dynamic:
        refuse_pinned_size(model)
    check_memory(model, height, width)
    model = model.eval()
    graph = ExportGraph(model, nodata=model.card.nodata if nodata is None else nodata).eval()
    inputs = example_inputs(model, height, width)
    reason = FIXED_SIZE.get(_family(model)) if dynamic is None else None
    note = f"fixed size: {reason}" if reason else ""
    want_dynamic = dynamic is True or (dynamic is None and not reason)
    program = None
    with _quiet_exporter():
        # One eager run first: a network that caches tensors on first use (PASMNet's closing disk) must cache
        # real ones, not the fake tensors of tracing (they would become constants of the graph).
        with torch.inference_mode():
            graph(*inputs)
        start = time.perf_counter()
        if want_dynamic:
            try:
                program = _to_onnx(graph, inputs, dynamic=True)
            except Exception as exc:  # noqa: BLE001 - torch.export raises many types for a pinned size
                if dynamic:
                    raise RsadaptError(f"{model.arch}: cannot export with dynamic height/width "
                                       f"({FIXED_SIZE.get(_family(model), _first_line(exc))}); "
                                       f"use --static") from None
                note = f"fixed size: the trace pins the size ({_first_line(exc)[:160]})"
        is_dynamic = program is not None
        if program is None:
            try:
                program = _to_onnx(graph, inputs, dynamic=False)
            except Exception as exc:  # noqa: BLE001
                raise RsadaptError(f"{model.arch}: cannot be exported to ONNX: {_first_line(exc)}") from None
        program.model.metadata_props.clear()
        program.model.metadata_props.update(_metadata(model, height, width, is_dynamic))
        try:  # serialised here, written by Python: a full disk is an error, not a half-written file
            data = program.model_proto.SerializeToString()
        except ValueError as exc:  # protobuf's 2 GiB limit of one message
            raise RsadaptError(f"{model.arch}: the ONNX graph is too large for one file ({_first_line(exc)})") \
                from None
    write_export(out, data, name=name)
    return {"out": str(out), "format": "onnx", "arch": model.arch, "tag": model.card.tag,
            "dynamic": is_dynamic, "size": [height, width], "opset": OPSET,
            "export_s": round(time.perf_counter() - start, 1), **({"note": note} if note else {})}


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def _metadata(model, height: int, width: int, dynamic: bool) -> dict[str, str]:
    """The card and the I/O contract as ONNX metadata (``rsadapt.card``, ``rsadapt.io``)."""
    return {
        "rsadapt.card": json.dumps(model.card.to_dict(), default=str),
        "rsadapt.io": json.dumps({"inputs": "left, right: float32 Bx{c}xHxW raw band values".format(c=model.in_chans),
                                  "outputs": "disparity: float32 Bx1xHxW left-view signed px (x_right = x - d); "
                                             "valid: bool Bx1xHxW left pixel holds data",
                                  "disp_range": list(model.disp_range), "dynamic_hw": dynamic,
                                  "size": [height, width]}),
    }


def onnx_max_difference(path: str | Path, model, sizes, nodata: float | None = None) -> dict[str, float]:
    """Largest |onnxruntime − torch| disparity (px) on the valid pixels at each ``(h, w)`` in ``sizes``;
    also checks the ``valid`` output equals torch's exactly."""
    try:
        import onnxruntime as ort
    except ModuleNotFoundError:
        raise RsadaptError("checking an export needs onnxruntime (pip install onnxruntime)") from None
    graph = ExportGraph(model.eval(), nodata=model.card.nodata if nodata is None else nodata).eval()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    result = {}
    for h, w in sizes:
        left, right = example_inputs(model, h, w, seed=h * 7919 + w)
        with torch.inference_mode():
            disp, valid = (t.numpy() for t in graph(left, right))
        got_disp, got_valid = session.run(list(OUTPUT_NAMES), {"left": left.numpy(), "right": right.numpy()})
        if not np.array_equal(got_valid, valid):
            raise RsadaptError(f"{path}: the exported validity mask differs from torch's at {h}x{w}")
        result[f"{h}x{w}"] = float(np.abs(got_disp - disp)[valid].max()) if valid.any() else 0.0
    return result


def export_torchscript(model, out: str | Path, *, height: int, width: int, nodata: float | None = None,
                       name=None) -> dict:
    """A traced TorchScript graph of :class:`ExportGraph` at the fixed ``height`` × ``width``.

    The archive is serialised in memory and written by :func:`write_export` (free space checked first,
    temp file renamed into place): torch's own file writer aborts the process on a full disk."""
    check_memory(model, height, width)
    model = model.eval()
    graph = ExportGraph(model, nodata=model.card.nodata if nodata is None else nodata).eval()
    inputs = example_inputs(model, height, width)
    start = time.perf_counter()
    with _quiet_exporter(), _tracing_backend(), torch.enable_grad():  # the portable path, as for ONNX
        try:
            traced = torch.jit.trace(graph, inputs, check_trace=False)
        except Exception as exc:  # noqa: BLE001 - tracing raises whatever the traced Python raises
            raise RsadaptError(f"{model.arch}: cannot be traced to TorchScript ({_first_line(exc)}); "
                               f"use --format onnx") from None
    extra = {"rsadapt.card.json": json.dumps(model.card.to_dict(), default=str)}
    buffer = io.BytesIO()
    with _quiet_exporter():  # recent torch warns that TorchScript is deprecated: the user asked for it
        torch.jit.save(traced, buffer, _extra_files=extra)
    write_export(out, buffer.getvalue(), name=name)
    return {"out": str(out), "format": "torchscript", "arch": model.arch, "tag": model.card.tag, "dynamic": False,
            "size": [height, width], "export_s": round(time.perf_counter() - start, 1)}


def torchscript_max_difference(path: str | Path, model, height: int, width: int) -> dict[str, float]:
    """Largest |TorchScript − eager| disparity (px) on the valid pixels at the traced size."""
    graph = ExportGraph(model.eval(), nodata=model.card.nodata).eval()
    left, right = example_inputs(model, height, width, seed=height * 7919 + width)
    with _quiet_exporter(), torch.inference_mode():
        traced = torch.jit.load(str(path))
        disp, valid = graph(left, right)
        got_disp, got_valid = traced(left, right)
    if not torch.equal(got_valid, valid):
        raise RsadaptError(f"{path}: the traced validity mask differs from eager torch at {height}x{width}")
    diff = (got_disp - disp).abs()[valid]
    return {f"{height}x{width}": float(diff.max()) if diff.numel() else 0.0}


def second_size(height: int, width: int) -> tuple[int, int]:
    """Another size to check a dynamic graph at: larger, and a multiple of no divisor the networks use."""
    return height + 19, width + 37
