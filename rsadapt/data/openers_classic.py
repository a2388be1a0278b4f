"""Openers of the classic (frame-camera) benchmarks: Middlebury, SceneFlow, KITTI."""
from __future__ import annotations


from ..errors import RsadaptError
from .base import PairRecord, StereoDataset
from .openers import _bands, _common, _no_pairs, _root


def open_middlebury(location: str, opts) -> StereoDataset:
    """Middlebury scenes: the 2014 layout ``<scene>/im0.png, im1.png, disp0.pfm[, disp1.pfm]`` (nodata
    +inf) anywhere under the root, or Pandora's ``<Name>_LEFT.tif`` / ``_RIGHT`` / ``_LEFT_GT`` /
    ``_RIGHT_GT`` files (nodata 0). ``?nodata=`` overrides the default of either layout."""
    root = _root(location, "middlebury")
    given = opts.pop("nodata")
    selection = _bands(opts)
    records, defaults = [], set()
    for im0 in sorted(root.rglob("im0.png")):
        scene = im0.parent
        if not (scene / "im1.png").is_file():
            raise RsadaptError(f"middlebury: {im0} has no im1.png beside it")
        d0, d1 = scene / "disp0.pfm", scene / "disp1.pfm"
        records.append(PairRecord(scene.name, im0, scene / "im1.png", d0 if d0.is_file() else None,
                                  d1 if d1.is_file() else None, city="middlebury", sensor="frame-camera"))
        defaults.add("inf")
    for left in sorted(p for p in root.rglob("*") if p.stem.upper().endswith("_LEFT") and p.suffix.lower() in (".tif", ".tiff", ".png")):
        name = left.stem[:-5]
        right = next((p for p in left.parent.glob(f"{name}_[Rr][Ii][Gg][Hh][Tt]{left.suffix}")), None)
        if right is None:
            continue
        gts = {s: next(iter(left.parent.glob(f"{name}_{s}_GT.*")), None) for s in ("LEFT", "RIGHT")}
        records.append(PairRecord(name, left, right, gts["LEFT"], gts["RIGHT"], city="middlebury",
                                  sensor="frame-camera"))
        defaults.add("0")
    if not records:
        raise _no_pairs("middlebury", root, "<scene>/im0.png + im1.png or <Name>_LEFT.tif + <Name>_RIGHT.tif")
    if given is None and len(defaults) > 1:
        raise RsadaptError(f"middlebury: {root} mixes layouts with different nodata (inf and 0); give ?nodata=")
    opts["nodata"] = given if given is not None else defaults.pop()
    nodata = _common(opts, None)
    return StereoDataset(records, kind="middlebury", spec=opts.spec, nodata=nodata, bands=selection)


def open_sceneflow(location: str, opts) -> StereoDataset:
    """SceneFlow: ``frames_<pass>pass/<...>/left/<n>.png`` with ``disparity/<...>/left/<n>.pfm`` (and
    ``right`` for the right view). ``?pass=clean`` (default) or ``final``. Disparities are positive."""
    root = _root(location, "sceneflow")
    nodata = _common(opts, None)
    selection = _bands(opts)
    render = (opts.pop("pass") or "clean").lower()
    if render not in ("clean", "final"):
        raise RsadaptError(f"{opts.spec}: option pass={render!r} must be clean or final")
    frames_name = f"frames_{render}pass"
    frame_roots = [root] if root.name == frames_name else sorted(p for p in root.rglob(frames_name) if p.is_dir())
    records = []
    for frames in frame_roots:
        disparity = frames.parent / "disparity"
        for left in sorted(frames.rglob("left/*.png")):
            rel = left.relative_to(frames)
            right = frames / rel.parent.parent / "right" / left.name
            disp = (disparity / rel).with_suffix(".pfm")
            disp_right = (disparity / rel.parent.parent / "right" / left.name).with_suffix(".pfm")
            if not right.is_file():
                raise RsadaptError(f"sceneflow: {left} has no right view {right}")
            records.append(PairRecord(str(rel.with_suffix("")).replace("/left/", "/"), left, right,
                                      disp if disp.is_file() else None, disp_right if disp_right.is_file() else None,
                                      city="sceneflow", sensor="synthetic-camera"))
    if not records:
        raise _no_pairs("sceneflow", root, f"{frames_name}/.../left/*.png")
    return StereoDataset(records, kind="sceneflow", spec=opts.spec, nodata=nodata, bands=selection)


def open_kitti(location: str, opts) -> StereoDataset:
    """KITTI 2015 (``image_2``, ``image_3``, ``disp_occ_0``) or 2012 (``colored_0``, ``colored_1``,
    ``disp_occ``) under the root or its ``training/`` folder; disparities are uint16 PNG d×256, 0 = none.
    ``?occ=0`` reads the non-occluded maps (``disp_noc*``)."""
    root = _root(location, "kitti")
    opts.pop("nodata")  # the format fixes it (0 in the PNG); accepted for uniform specs
    selection = _bands(opts)
    occ = opts.pop_bool("occ", True)
    if (root / "training").is_dir() and not (root / "image_2").is_dir() and not (root / "colored_0").is_dir():
        root = root / "training"
    layouts = [("image_2", "image_3", "disp_occ_0" if occ else "disp_noc_0", "kitti2015"),
               ("colored_0", "colored_1", "disp_occ" if occ else "disp_noc", "kitti2012")]
    records = []
    for left_dir, right_dir, disp_dir, name in layouts:
        if not (root / left_dir).is_dir():
            continue
        for left in sorted((root / left_dir).glob("*_10.png")):
            right = root / right_dir / left.name
            disp = root / disp_dir / left.name
            if not right.is_file():
                raise RsadaptError(f"kitti: {left} has no right image {right}")
            records.append(PairRecord(left.stem, left, right, disp if disp.is_file() else None,
                                      city=name, sensor="frame-camera", encoding="kitti"))
    if not records:
        raise _no_pairs("kitti", root, "image_2/*_10.png + image_3/ (or colored_0/ + colored_1/)")
    return StereoDataset(records, kind="kitti", spec=opts.spec, nodata=0.0, bands=selection)
