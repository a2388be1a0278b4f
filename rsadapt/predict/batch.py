"""Batch specs: the (left, right) pairs of a folder, a list file or a file-backed dataset, and the outputs
each pair writes in ``--out-dir``."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import RsadaptError
from ..utils import OutputError
from .outputs import OUTPUTS, PRIMARY, SceneOutputs, dir_outputs


def _pairs_from_folder(folder: Path) -> list[tuple[Path, Path]]:
    left_dir, right_dir = folder / "left", folder / "right"
    if not (left_dir.is_dir() and right_dir.is_dir()):
        raise RsadaptError(f"batch folder {folder} must hold left/ and right/ subfolders")
    pairs = []
    for left in sorted(p for p in left_dir.iterdir() if p.is_file() and not p.name.startswith(".")):
        candidates = [right_dir / left.name.replace("LEFT", "RIGHT").replace("left", "right"), right_dir / left.name]
        right = next((c for c in candidates if c.is_file()), None)
        if right is None:
            raise RsadaptError(f"no right image for {left} in {right_dir} (tried {candidates[0].name})")
        pairs.append((left, right))
    return pairs


def _pairs_from_list(list_file: Path) -> list[tuple[Path, Path]]:
    pairs = []
    try:
        text = list_file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        raise RsadaptError(f"batch spec {list_file}: not a readable text list of 'LEFT RIGHT' lines ({reason})") from None
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 2:
            raise RsadaptError(f"{list_file}:{number}: expected 'LEFT RIGHT', got {line!r}")
        left, right = (Path(f) if Path(f).is_absolute() else list_file.parent / f for f in fields)
        pairs.append((left, right))
    return pairs


def batch_pairs(spec: str) -> list[tuple[Path, Path]]:
    """(left, right) paths of a batch spec: a folder with left/ and right/, a text file of 'LEFT RIGHT'
    lines, or a dataset spec (``us3d:DIR``) whose records are files."""
    path = Path(spec)
    if path.is_dir():
        pairs = _pairs_from_folder(path)
    elif path.is_file():
        pairs = _pairs_from_list(path)
    elif ":" in spec:
        from ..api import load_dataset

        dataset = load_dataset(spec)
        records = getattr(dataset, "records", None)
        if not records or not all(hasattr(r, "left") for r in records):
            raise RsadaptError(f"batch spec {spec!r}: predict works on image files; this dataset has none "
                               f"(generated data? write it first with `rsadapt synth --out DIR`)")
        pairs = [(Path(r.left), Path(r.right)) for r in records]
    else:
        raise RsadaptError(f"batch spec {spec!r} is neither a folder, a list file nor a dataset spec")
    if not pairs:
        raise RsadaptError(f"batch spec {spec!r} holds no pairs")
    return pairs


@dataclass
class SceneJob:
    """One pair of a batch and the files it writes."""

    name: str  # the left file's stem: the key of the scene in the ledger and its outputs' prefix
    left: Path
    right: Path
    outputs: SceneOutputs


def scene_outputs(out_dir: Path, stem: str, **selected: bool) -> SceneOutputs:
    """``OUT_DIR/<stem>_disp.tif`` and the other outputs switched on, by their
    :attr:`rsadapt.predict.outputs.Output.selector` (``right_view=True``: ``_disp_right``, ``confidence=True``,
    ``validity=True``)."""
    return dir_outputs(out_dir, stem, selected)


def plan_batch(spec: str, out_dir, **products: bool) -> list[SceneJob]:
    """The jobs of a batch spec; every name clash and every output that is an input is refused here,
    before the first prediction."""
    out_dir = Path(out_dir)
    pairs = batch_pairs(spec)
    jobs, by_stem = [], {}
    for left, right in pairs:
        if left.stem in by_stem:
            raise RsadaptError(f"batch spec {spec!r}: {by_stem[left.stem]} and {left} share the file stem "
                               f"{left.stem!r}, so both would be written to {out_dir / (left.stem + OUTPUTS[PRIMARY].suffix)}; "
                               f"rename one of them")
        by_stem[left.stem] = left
        jobs.append(SceneJob(left.stem, left, right, scene_outputs(out_dir, left.stem, **products)))
    inputs = {os.path.abspath(p) for pair in pairs for p in pair}
    for job in jobs:
        for _, target in job.outputs.items():
            if os.path.abspath(target) in inputs:
                raise OutputError(f"--out-dir {out_dir}: output {target} is also an input; refusing to overwrite it")
    return jobs


def predict_batch(model, spec: str, out_dir, *, right_view: bool = False, **kwargs) -> list[dict[str, Any]]:
    """:func:`rsadapt.predict.scene.predict_scene` over every pair of a batch spec, one after the other;
    outputs ``OUT_DIR/<left stem>_disp.tif`` (and ``_disp_right.tif``)."""
    from .scene import predict_scene

    results = []
    for job in plan_batch(spec, out_dir, right_view=right_view):
        o = job.outputs
        results.append(predict_scene(model, job.left, job.right, o.disp, right_out=o.disp_right, **kwargs))
    return results
