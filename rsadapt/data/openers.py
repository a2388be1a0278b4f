"""Openers of the built-in on-disk satellite dataset kinds (us3d, whu, list, folder); the frame-camera
benchmarks are in :mod:`.openers_classic`. Each ``open_<kind>(location, options)`` pops the options it
understands and returns a :class:`~rsadapt.data.base.StereoDataset` (files are read by :mod:`.files`)."""
from __future__ import annotations

import re
import warnings
from pathlib import Path

from ..errors import RsadaptError
from ..io._common import IMAGE_SUFFIXES, NUMPY_SUFFIXES
from .base import PairRecord, StereoDataset, nodata_value, parse_band_selection

# every image file rsadapt.io reads (TIFF, PNG, JPEG, PFM and the GDAL formats: JPEG2000, NITF, VRT, ...),
# but not .npy / .npz, which are caches as often as images in a user's folder
IMAGE_EXTS = tuple(s for s in IMAGE_SUFFIXES if s not in NUMPY_SUFFIXES)
US3D_CITIES = {"JAX": "Jacksonville", "OMA": "Omaha", "ATL": "Atlanta", "UCSD": "San Diego"}
WHU_CITIES = {"KM": "Kunming", "QC": "Qichun", "YD": "Yingde", "SG": "Shaoguan", "WH": "Wuhan", "HY": "Hengyang"}
METADATA_FILE = "rsadapt_metadata.json"


def _root(location: str, kind: str) -> Path:
    root = Path(location).expanduser()
    if not root.exists():
        raise RsadaptError(f"{kind}: dataset root not found: {root}")
    return root


def _no_pairs(kind: str, root: Path, expected: str) -> RsadaptError:
    return RsadaptError(f"{kind}: no stereo pairs found under {root} (expected {expected})")


def _common(opts, default_nodata):
    return nodata_value(opts.pop("nodata", default_nodata), opts.spec)


def _bands(opts):
    return parse_band_selection(opts.pop("bands"), opts.spec)


def _read_metadata(root: Path) -> dict:
    path = root / METADATA_FILE if root.is_dir() else None
    if path is None or not path.is_file():
        return {}
    from ..jsonfile import read_json

    return read_json(path, "dataset metadata", require_object=True)


def city_from_name(name: str) -> str:
    prefix = re.split(r"[_\-]", Path(name).name, maxsplit=1)[0].upper()
    return US3D_CITIES.get(prefix) or WHU_CITIES.get(prefix) or "unknown"


# -- US3D / DFC2019 track 2 ---------------------------------------------------------------------------
def open_us3d(location: str, opts) -> StereoDataset:
    """Tiles ``<TILE>_LEFT_RGB.tif`` / ``_RIGHT_RGB`` / ``_LEFT_DSP`` (+ ``_RIGHT_DSP``), matched by tile
    name anywhere under the root (the release splits them over track2-data/ and track2-truth/)."""
    root = _root(location, "us3d")
    nodata = _common(opts, -999.0)
    bands_opt = opts.pop("bands")
    msi = bands_opt is not None and bands_opt.lower().startswith("msi")
    selection = None
    if bands_opt is not None and bands_opt.lower() not in ("msi", "rgb"):
        selection = parse_band_selection(bands_opt.split(":", 1)[1] if msi else bands_opt, opts.spec)
    files: dict[str, Path] = {}
    candidates = [root] if root.is_file() else sorted(root.rglob("*"))
    for p in candidates:
        if p.suffix.lower() in (".tif", ".tiff") and p.is_file():
            files.setdefault(p.stem.upper(), p)
    meta = _read_metadata(root).get("tiles", {})
    image = "MSI" if msi else "RGB"
    records = []
    for key in sorted(k for k in files if k.endswith(f"_LEFT_{image}")):
        tile = files[key].stem[: -len(f"_LEFT_{image}")]
        up = tile.upper()
        right = files.get(f"{up}_RIGHT_{image}")
        if right is None:
            warnings.warn(f"us3d: {files[key]} has no {tile}_RIGHT_{image} under {root}; tile skipped",
                          RuntimeWarning, stacklevel=3)
            continue
        info = meta.get(tile, {})
        records.append(PairRecord(tile, files[key], right, files.get(f"{up}_LEFT_DSP"), files.get(f"{up}_RIGHT_DSP"),
                                  city=info.get("city") or city_from_name(tile),
                                  sensor=info.get("sensor", "WorldView-3")))
    if not records:
        raise _no_pairs("us3d", root, f"<TILE>_LEFT_{image}.tif with <TILE>_RIGHT_{image}.tif")
    bit_depth = _read_metadata(root).get("msi_bit_depth" if msi else "bit_depth") or (11 if msi else None)
    return StereoDataset(records, kind="us3d", spec=opts.spec, nodata=nodata, bands=selection, bit_depth=bit_depth)


# -- WHU-Stereo -------------------------------------------------------------------------------------
WHU_SPLITS = ("train", "val", "test")


def open_whu(location: str, opts) -> StereoDataset:
    """``{train,val,test}/{left,right,disp}/<CITY>_left_<n>.tiff``; ``whu:PATH:split`` picks one split."""
    path, split = location, None
    head, sep, tail = location.rpartition(":")
    if sep and tail.lower() in WHU_SPLITS:
        path, split = head, tail.lower()
    root = _root(path, "whu")
    nodata = _common(opts, -999.0)
    selection = _bands(opts)
    if (root / "left").is_dir():
        split_dirs = [root]
    else:
        split_dirs = [root / s for s in ((split,) if split else WHU_SPLITS) if (root / s / "left").is_dir()]
    records = []
    pattern = re.compile(r"^(?P<city>[A-Za-z]+)_left_(?P<n>\w+)$", re.IGNORECASE)
    for sdir in split_dirs:
        for left in sorted(p for p in (sdir / "left").iterdir() if p.suffix.lower() in (".tif", ".tiff")):
            m = pattern.match(left.stem)
            if not m:
                continue
            city, n = m.group("city"), m.group("n")
            right = left.parent.parent / "right" / f"{city}_right_{n}{left.suffix}"
            disp = left.parent.parent / "disp" / f"{city}_disparity_{n}{left.suffix}"
            if not right.is_file():
                raise RsadaptError(f"whu: {left} has no right image {right}")
            records.append(PairRecord(f"{sdir.name}/{left.stem}", left, right, disp if disp.is_file() else None,
                                      city=WHU_CITIES.get(city.upper(), city.upper()), sensor="GaoFen-7"))
    if not records:
        raise _no_pairs("whu", root, f"{split or '{train,val,test}'}/left/<CITY>_left_<n>.tiff")
    return StereoDataset(records, kind="whu", spec=opts.spec, nodata=nodata, bands=selection)


# -- list file and folder -----------------------------------------------------------------------------
def open_list(location: str, opts) -> StereoDataset:
    """A text file of lines ``left right [disp]`` relative to the file's folder; ``#`` starts a comment."""
    path = Path(location).expanduser()
    if not path.is_file():
        raise RsadaptError(f"list: list file not found: {path}")
    nodata = _common(opts, None)
    selection = _bands(opts)
    city, sensor = opts.pop("city"), opts.pop("sensor", "unknown")
    records = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) not in (2, 3):
            raise RsadaptError(f"{path}:{lineno}: expected 'left right [disp]', got {len(fields)} fields")
        files = [(path.parent / f) if not Path(f).is_absolute() else Path(f) for f in fields]
        for f in files:
            if not f.is_file():
                raise RsadaptError(f"{path}:{lineno}: file not found: {f}")
        records.append(PairRecord(files[0].stem, files[0], files[1], files[2] if len(files) == 3 else None,
                                  city=city or city_from_name(files[0].name), sensor=sensor))
    if not records:
        raise RsadaptError(f"list: {path} lists no stereo pairs")
    return StereoDataset(records, kind="list", spec=opts.spec, nodata=nodata, bands=selection)


def _sorted_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)


def open_folder(location: str, opts) -> StereoDataset:
    """``left/``, ``right/`` and optional ``disp/`` (and ``disp_right/``), paired by sorted file name."""
    root = _root(location, "folder")
    nodata = _common(opts, None)
    selection = _bands(opts)
    city, sensor = opts.pop("city"), opts.pop("sensor", "unknown")
    if not (root / "left").is_dir() or not (root / "right").is_dir():
        raise _no_pairs("folder", root, "left/ and right/ sub-folders")
    lefts, rights = _sorted_images(root / "left"), _sorted_images(root / "right")
    if len(lefts) != len(rights):
        raise RsadaptError(f"folder: {root / 'left'} has {len(lefts)} images but {root / 'right'} has {len(rights)}")
    extra = {}
    for name in ("disp", "disp_right"):
        if (root / name).is_dir():
            extra[name] = _sorted_images(root / name)
            if len(extra[name]) != len(lefts):
                raise RsadaptError(f"folder: {root / name} has {len(extra[name])} files for {len(lefts)} pairs")
    records = [PairRecord(left.stem, left, right, extra["disp"][i] if "disp" in extra else None,
                          extra["disp_right"][i] if "disp_right" in extra else None,
                          city=city or city_from_name(left.name), sensor=sensor)
               for i, (left, right) in enumerate(zip(lefts, rights))]
    if not records:
        raise _no_pairs("folder", root, "images in left/ and right/")
    return StereoDataset(records, kind="folder", spec=opts.spec, nodata=nodata, bands=selection)
