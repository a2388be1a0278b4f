"""What ``rsadapt predict`` can write for a scene, declared once: :data:`OUTPUTS`, one :class:`Output` per
file (name, GeoTIFF dtype and nodata, file suffix in ``--out-dir``, the views it needs, the function that
computes its rows, its CLI flags). Every path reads this table: one scene (:func:`rsadapt.predict.scene.predict_scene`),
a batch dealt to processes and one scene in bands of rows (:mod:`rsadapt.predict.dealing`,
:mod:`rsadapt.predict.bands`), the CLI's flags and checks, the ledger's settings and the JSON summaries.

An output's rows are computed from :class:`Rows`: the accumulated tile sums of those rows (the blended
views) and the input rows. Everything an output computes must be row-local, so that any banding of the
scene gives the same bits. A new output is one :func:`register_output` call with its compute function.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import RsadaptError
from ..utils import OutputError, check_output
from .accumulate import VIEWS, blended
from .confidence import lr_products
from .tiling import OUTPUT_NODATA, data_mask

PRIMARY = "disp"  # the left disparity: every scene writes it (--out; DIR/<stem>_disp.tif)
LR_VIEWS = ("left", "right", "confidence")  # the left-right check: both views and the network's own confidence


@dataclass(frozen=True)
class Output:
    """One output file of a scene.

    ``compute(rows)`` returns its H×W rows (``dtype``) from a :class:`Rows`; ``views`` are the tiler's views
    it reads (``"left"`` is always predicted); ``nodata`` is the GeoTIFF's nodata tag; ``georef`` the input
    whose georeference it carries. CLI: one scene writes it to the path of ``flag``; with ``--out-dir`` it
    is ``DIR/<stem><suffix>``, asked for by ``dir_flag`` when it has one (``--right-view``), else by ``flag``
    without a path. ``summary``: its key in the JSON summary (``listed``: there even when not written, as
    None); ``keyword``: its path argument of :func:`rsadapt.predict.scene.predict_scene`.
    """

    name: str
    compute: Callable[["Rows"], np.ndarray]
    help: str
    dtype: Any = np.float32
    nodata: float | None = OUTPUT_NODATA
    views: tuple[str, ...] = ("left",)
    georef: str = "left"
    flag: str = ""  # default: --<name>
    metavar: str | None = "X.tif"
    dir_flag: str | None = None
    dir_help: str = ""
    summary: str = ""  # default: the name
    listed: bool = False
    keyword: str = ""  # default: <name>_out
    suffix: str = ""  # default: _<name>.tif

    def __post_init__(self) -> None:
        for field, value in (("flag", f"--{self.name.replace('_', '-')}"), ("summary", self.name),
                             ("keyword", f"{self.name}_out"), ("suffix", f"_{self.name}.tif")):
            if not getattr(self, field):
                object.__setattr__(self, field, value)

    @property
    def needs_right(self) -> bool:
        """Its rows need the right view (and the right image's rows, for its nodata)."""
        return "right" in self.views

    @property
    def dest(self) -> str:
        return _dest(self.flag)

    @property
    def dir_dest(self) -> str | None:
        return _dest(self.dir_flag) if self.dir_flag else None

    @property
    def selector(self) -> str:
        """Its switch with ``--out-dir`` / ``--batch``: the keyword of :func:`rsadapt.predict.batch.scene_outputs`
        and of the ledger's settings (``right_view``, ``confidence``, ...)."""
        return _dest(self.dir_flag or self.flag)


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


OUTPUTS: dict[str, Output] = {}  # in the order outputs are written (and listed in summaries and --help)


def register_output(output: Output) -> Output:
    """Add ``output`` to :data:`OUTPUTS` (after the others); refuses a name, flag or keyword already taken,
    views the tiler does not predict and an unknown ``georef``."""
    if output.name in OUTPUTS:
        raise RsadaptError(f"predict output {output.name!r} is already registered")
    taken = {f for o in OUTPUTS.values() for f in (o.flag, o.dir_flag) if f}
    for flag in (output.flag, output.dir_flag):
        if flag in taken:
            raise RsadaptError(f"predict output {output.name!r}: {flag} is already the flag of another output")
    if output.keyword in {o.keyword for o in OUTPUTS.values()}:
        raise RsadaptError(f"predict output {output.name!r}: keyword {output.keyword!r} is already taken")
    unknown = [v for v in output.views if v not in VIEWS]
    if unknown or output.georef not in ("left", "right"):
        raise RsadaptError(f"predict output {output.name!r}: views must be among {', '.join(VIEWS)} and georef "
                           f"'left' or 'right', got views {output.views} and georef {output.georef!r}")
    OUTPUTS[output.name] = output
    return output


def unregister_output(name: str) -> None:
    """Remove a registered output (the built-in disparity stays)."""
    if name == PRIMARY:
        raise RsadaptError(f"the predict output {PRIMARY!r} cannot be removed")
    OUTPUTS.pop(name)


# -- finishing rows -------------------------------------------------------------------------------------
@dataclass
class RowSpec:
    """What finishing rows needs beyond the sums: the model's range, the inputs' nodata, the left-right tolerance."""

    disp_range: tuple[int, int] | None = None
    left_nodata: float | None = None
    right_nodata: float | None = None
    lr_threshold: float = 1.0


def row_spec(model, left_nodata, right_nodata, lr_threshold: float = 1.0) -> RowSpec:
    disp_range = getattr(model, "disp_range", None)
    return RowSpec(tuple(int(v) for v in disp_range) if disp_range is not None else None,
                   left_nodata, right_nodata, float(lr_threshold))


class Rows:
    """Rows of a scene to finish: ``sums`` (the accumulated ``"weights"`` and views of those rows), the input
    rows (``right_rows``: needed only by outputs that need the right view) and what outputs compute from
    them, each computed once."""

    def __init__(self, sums: dict[str, np.ndarray], left_rows: np.ndarray, right_rows: np.ndarray | None,
                 spec: RowSpec) -> None:
        self.sums, self.left_rows, self.right_rows, self.spec = sums, left_rows, right_rows, spec
        self.weights = sums["weights"]
        self._done: dict[Any, Any] = {}

    def _once(self, key, make: Callable[[], Any]) -> Any:
        if key not in self._done:
            self._done[key] = make()
        return self._done[key]

    @property
    def left_has(self) -> np.ndarray:
        """Where the left image holds data (:func:`rsadapt.predict.tiling.data_mask`)."""
        return self._once("left_has", lambda: data_mask(self.left_rows, self.spec.left_nodata))

    @property
    def right_has(self) -> np.ndarray:
        return self._once("right_has", lambda: data_mask(self.right_rows, self.spec.right_nodata))

    def view(self, name: str) -> np.ndarray:
        """The blended disparity of view ``"left"`` / ``"right"``: float32, NaN where no tile counted, the
        view holds no data or the sum is not finite."""
        def make():
            d = blended(self.sums.get(name), self.weights, self.left_has if name == "left" else self.right_has)
            d[~np.isfinite(d)] = np.nan
            return d
        return self._once(("view", name), make)

    def disparity(self, name: str) -> np.ndarray:
        """:meth:`view` as written: −999 where it is NaN."""
        d = self.view(name).copy()
        d[np.isnan(d)] = OUTPUT_NODATA
        return d

    def network_confidence(self) -> np.ndarray | None:
        """The blended confidence of the network itself (None for a network without one)."""
        if "confidence" not in self.sums:
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.sums["confidence"] / self.weights

    def left_right(self) -> tuple[np.ndarray, np.ndarray]:
        """``(validity, confidence)`` of the left-right check (:func:`rsadapt.predict.confidence.lr_products`)."""
        return self._once("lr", lambda: lr_products(
            self.view("left"), self.view("right"), self.left_has & (self.weights > 0), self.right_has,
            disp_range=self.spec.disp_range, network_confidence=self.network_confidence(),
            threshold=self.spec.lr_threshold))


def finish_rows(sums: dict[str, np.ndarray], left_rows: np.ndarray, right_rows: np.ndarray | None, spec: RowSpec,
                names) -> dict[str, np.ndarray]:
    """The rows of the outputs ``names`` from the accumulated sums of those rows (:class:`Rows`)."""
    rows = Rows(sums, left_rows, right_rows, spec)
    return {name: OUTPUTS[name].compute(rows) for name in names}


def _confidence(rows: Rows) -> np.ndarray:
    confidence = rows.left_right()[1].copy()
    confidence[~np.isfinite(confidence)] = OUTPUT_NODATA
    return confidence


register_output(Output(PRIMARY, lambda rows: rows.disparity("left"), "output float32 GeoTIFF (nodata -999)",
                       flag="--out", metavar=None, summary="out", listed=True, keyword="out_path"))
register_output(Output("disp_right", lambda rows: rows.disparity("right"), "also write the right-view disparity",
                       views=("right",), georef="right", flag="--right-out", metavar="DR.tif", dir_flag="--right-view",
                       dir_help="with --out-dir: also write <stem>_disp_right.tif", summary="right_out", listed=True,
                       keyword="right_out"))
register_output(Output("confidence", _confidence, "also write the confidence map (float32 in [0, 1], from the "
                       "left-right check and the network's own confidence); with --out-dir / --batch a flag: "
                       "DIR/<stem>_confidence.tif", views=LR_VIEWS, metavar="C.tif"))
register_output(Output("validity", lambda rows: rows.left_right()[0], "also write the validity bitmask (uint8: 1 "
                       "nodata, 2 out of range, 4 left-right inconsistent, 8 occluded; 0 = valid); with --out-dir / "
                       "--batch a flag", dtype=np.uint8, nodata=None, views=LR_VIEWS, metavar="V.tif"))


# -- the files of one scene -----------------------------------------------------------------------------
class SceneOutputs:
    """The files one scene writes, by output name in :data:`OUTPUTS` order: ``disp`` always, the others
    when given (``SceneOutputs(disp, disp_right=..., validity=...)``; ``outputs.confidence`` is None when
    it is not written)."""

    def __init__(self, disp, **paths) -> None:
        for name in paths:
            if name not in OUTPUTS or name == PRIMARY:
                raise TypeError(f"SceneOutputs() got an unexpected keyword argument {name!r}")
        given = {PRIMARY: Path(disp), **paths}
        self.paths: dict[str, Path] = {name: Path(given[name]) for name in OUTPUTS if given.get(name) is not None}

    def __getattr__(self, name: str):
        if name in OUTPUTS:
            return self.__dict__.get("paths", {}).get(name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __eq__(self, other) -> bool:
        return isinstance(other, SceneOutputs) and self.paths == other.paths

    def __repr__(self) -> str:
        return f"SceneOutputs({', '.join(f'{k}={str(v)!r}' for k, v in self.paths.items())})"

    def items(self) -> list[tuple[str, Path]]:
        return list(self.paths.items())

    @property
    def outputs(self) -> list[Output]:
        return [OUTPUTS[name] for name in self.paths]

    @property
    def views(self) -> tuple[str, ...]:
        """The views the tiler predicts for these outputs (the left one always: the weights come with it)."""
        wanted = {"left", *(v for o in self.outputs for v in o.views)}
        return tuple(v for v in VIEWS if v in wanted)

    @property
    def needs_right(self) -> bool:
        """The right view is predicted for its own output and for the left-right check."""
        return "right" in self.views

    def keywords(self) -> dict[str, Path]:
        """The paths other than ``disp`` as keyword arguments of :func:`rsadapt.predict.scene.predict_scene`."""
        return {OUTPUTS[name].keyword: path for name, path in self.paths.items() if name != PRIMARY}

    def summary(self) -> dict[str, str | None]:
        """The paths' part of a JSON summary (``out``, ``right_out``, ...)."""
        return {o.summary: str(self.paths[o.name]) if o.name in self.paths else None for o in OUTPUTS.values()
                if o.name in self.paths or o.listed}


def outputs_of_keywords(out_path, keywords: dict[str, Any], function: str) -> SceneOutputs:
    """The :class:`SceneOutputs` of ``out_path`` and the output keyword arguments of ``function`` (None: not
    written)."""
    by_keyword = {o.keyword: o.name for o in OUTPUTS.values() if o.name != PRIMARY}
    for key in keywords:
        if key not in by_keyword:
            raise TypeError(f"{function}() got an unexpected keyword argument {key!r}")
    return SceneOutputs(out_path, **{by_keyword[k]: p for k, p in keywords.items() if p is not None})


def dir_outputs(out_dir, stem: str, selected: dict[str, bool], function: str = "scene_outputs") -> SceneOutputs:
    """``OUT_DIR/<stem>_disp.tif`` and ``OUT_DIR/<stem><suffix>`` of each output switched on in ``selected``
    (by :attr:`Output.selector`)."""
    by_selector = {o.selector: o for o in OUTPUTS.values() if o.name != PRIMARY}
    for key in selected:
        if key not in by_selector:
            raise TypeError(f"{function}() got an unexpected keyword argument {key!r}")
    out_dir = Path(out_dir)
    return SceneOutputs(out_dir / f"{stem}{OUTPUTS[PRIMARY].suffix}",
                        **{o.name: out_dir / f"{stem}{o.suffix}" for key, o in by_selector.items() if selected.get(key)})


def check_scene_outputs(left, right, outputs: SceneOutputs) -> None:
    """Refuse, before any work, an output that is an input, a folder, unwritable, or the same as another."""
    inputs = [Path(left), Path(right)]
    seen: dict[str, str] = {}
    for name, path in outputs.items():
        flag = OUTPUTS[name].flag
        key = os.path.abspath(path)
        if key in seen:
            raise OutputError(f"{flag} {path} is the same file as {seen[key]}")
        seen[key] = flag
        check_output(path, inputs=inputs, what=flag)
        inputs.append(Path(path))
