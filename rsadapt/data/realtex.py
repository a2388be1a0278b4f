"""``realtex:PATH[+PATH2…][:N][:seed]``: stereo pairs with real satellite texture and exact ground truth.

Each sample takes a crop of a real image (either view of a US3D-layout pair, or any image under PATH),
keeps it as the left view, and synthesises the right view by warping it with a signed disparity field:

- ``field=synth``: heights of a procedural scene (buildings, trees, terrain of the generator's region
  presets) scaled to a random base-to-height ratio, around a random reference plane (both signs), plus a
  terrain offset and tilt;
- ``field=gt``: the source pair's own LiDAR disparity (holes filled from the nearest valid pixel,
  rescaled and shifted at random), so buildings in the field are the buildings in the image.

The warp is z-ordered (a right-view column shows the left pixel of largest disparity among those that
land on it: the higher surface hides the lower one), and a right-view column that looks at a wall
(a disparity jump, seen in no left pixel) is filled with the roof-side texture darkened as a facade.
Then the right view gets the radiometry of another acquisition date (shadows cast by the field for
another sun, vegetation season, per-band gain and gamma, haze), sensor MTF and noise for both views,
and a sub-pixel vertical offset, as left by an imperfect epipolar rectification.

``real=P`` returns, with probability P, a random crop of the source pair itself with its own LiDAR
disparity (sparse, nodata as NaN) — the supervised real-source term — when the source has ground truth.

The left disparity and the right-view disparity (mirror convention) are exact for every warped pixel;
``occlusion`` marks left pixels hidden in (or out of) the right view, ``occlusion_right`` right pixels
that see a wall.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import RsadaptError
from .base import GeneratedDataset
from .synth.presets import REGIONS
from .synth.render import cast_shadows, visible_surface
from .synth.scene import fbm, make_scene

DEFAULT_COUNT = 1000
DEFAULT_SIZE = 256
IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".jp2")
FIELDS = ("synth", "gt", "mix")


# -- the warp ----------------------------------------------------------------------------------------
def warp_margin(max_disp: float) -> int:
    """Columns a warped crop reads on each side of its ``size`` columns for fields up to ±``max_disp``."""
    return int(math.ceil(float(max_disp))) + 2


def fill_nearest(disp: np.ndarray) -> np.ndarray:
    """NaN holes filled with the value of the nearest valid pixel (a plausible surface for warping)."""
    bad = ~np.isfinite(disp)
    if not bad.any():
        return disp.astype(np.float32, copy=True)
    if bad.all():
        return np.zeros_like(disp, dtype=np.float32)
    _, labels = cv2.distanceTransformWithLabels(bad.astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    rows, cols = np.nonzero(~bad)
    # labels number the zero (valid) pixels in raster order, which is np.nonzero's order
    flat = disp[rows, cols]
    return flat[labels - 1].astype(np.float32)


def _sample_rows(image: np.ndarray, map_x: np.ndarray) -> np.ndarray:
    """image (H×W×C) sampled at fractional columns ``map_x`` (H×U) of each row, linearly."""
    h = image.shape[0]
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], map_x.shape)
    out = [cv2.remap(np.ascontiguousarray(image[..., c]), map_x.astype(np.float32), np.ascontiguousarray(map_y),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for c in range(image.shape[2])]
    return np.stack(out, axis=-1)


def forward_warp(image: np.ndarray, disp: np.ndarray, out_cols: np.ndarray | None = None,
                 wall_gain: float = 0.6) -> dict:
    """Synthesise the right view of ``image`` (the left view, H×W×C float) under left disparity ``disp``
    (H×W, x_right = x_left − d), z-ordered.

    Returns ``right`` (H×U×C for the right-view columns ``out_cols``, default all W), ``disp_right``
    (x_left = x_right + d_r), ``occlusion`` (H×W, left pixel hidden or out of view), ``wall`` (H×U, right
    pixel that sees a disparity jump, filled with the higher side's texture times ``wall_gain``).
    """
    h, w = disp.shape
    if image.shape[:2] != (h, w):
        raise RsadaptError(f"forward_warp: image {image.shape[:2]} and disparity {disp.shape} differ in size")
    cols = np.arange(w, dtype=np.float64) if out_cols is None else np.asarray(out_cols, np.float64)
    profile = disp.astype(np.float64)
    targets = np.broadcast_to(cols[None], (h, cols.size))
    # right column u sees ground column x with x − d(x) = u: the generator's viewing ray with a = −1
    x, z, j = visible_surface(profile, -1.0, np.ascontiguousarray(targets))
    right = _sample_rows(image, x)
    z0, z1 = np.take_along_axis(profile, j, 1), np.take_along_axis(profile, np.minimum(j + 1, w - 1), 1)
    frac = x - j
    wall = (np.abs(z1 - z0) > 1.0) & (frac > 1e-3) & (frac < 1 - 1e-3)
    if wall.any():
        r, c = np.nonzero(wall)
        upper = np.where(z1[r, c] > z0[r, c], np.minimum(j[r, c] + 1, w - 1), j[r, c])
        right[r, c] = image[r, upper] * np.float32(wall_gain)
    xs = np.broadcast_to(np.arange(w, dtype=np.float64)[None], (h, w))
    col_in_right = xs - profile
    # a left pixel is hidden when a surface point to its right lands on its right-view column or left
    # of it (ties go to the higher, right-hand surface, the one the right view shows)
    ahead = np.minimum.accumulate(col_in_right[:, ::-1], axis=1)[:, ::-1]
    ahead = np.concatenate([ahead[:, 1:], np.full((h, 1), np.inf)], axis=1)
    seen = col_in_right < ahead - 1e-3
    occlusion = ~seen | (col_in_right < cols.min()) | (col_in_right > cols.max())
    return {"right": right.astype(np.float32), "disp_right": z.astype(np.float32), "occlusion": occlusion,
            "wall": wall, "x_left": x}


def vertical_shift(image: np.ndarray, dy: float) -> np.ndarray:
    """Content moved ``dy`` rows down (sub-pixel, linear): out(x, y) = image(x, y − dy)."""
    if dy == 0:
        return image
    h, w = image.shape[:2]
    map_x = np.broadcast_to(np.arange(w, dtype=np.float32)[None], (h, w))
    map_y = np.broadcast_to((np.arange(h, dtype=np.float32) - np.float32(dy))[:, None], (h, w))
    chans = [cv2.remap(np.ascontiguousarray(image[..., c]), np.ascontiguousarray(map_x), np.ascontiguousarray(map_y),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for c in range(image.shape[2])]
    return np.stack(chans, axis=-1)


# -- fields and radiometry -----------------------------------------------------------------------------
def synth_field(rng: np.random.Generator, shape: tuple[int, int], max_abs: float) -> np.ndarray:
    """A signed disparity field from a procedural scene of a random region preset."""
    region = REGIONS[list(REGIONS)[int(rng.integers(len(REGIONS)))]]
    gsd = float(rng.uniform(0.3, 0.6))
    scene = make_scene(rng, region, shape, gsd)
    z = scene.dsm / gsd
    lo, hi = np.percentile(z, [1, 99.5])
    ref = lo + rng.uniform(0.0, 0.9) * (hi - lo)  # reference plane: disparities of both signs
    spread = max(hi - lo, 1e-3)
    amplitude = rng.uniform(4.0, 0.6 * max_abs)  # px between the 1st and 99.5th height percentiles
    field = (z - ref) * (amplitude / spread)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    offset = rng.uniform(-0.35, 0.35) * max_abs
    tilt = rng.uniform(-0.02, 0.02, 2)
    field = field + offset + tilt[0] * (xx - w / 2) + tilt[1] * (yy - h / 2)
    return np.clip(field, -max_abs, max_abs).astype(np.float32)


def gt_field(rng: np.random.Generator, disp: np.ndarray, max_abs: float) -> np.ndarray:
    filled = fill_nearest(disp)
    filled = cv2.medianBlur(filled, 3)
    field = filled * rng.uniform(0.7, 1.4) + rng.uniform(-6, 6)
    # sub-pixel relief the integer LiDAR lacks
    field += 0.4 * fbm(rng, disp.shape, 24.0, octaves=3)
    return np.clip(field, -max_abs, max_abs).astype(np.float32)


def _vegetation(image: np.ndarray) -> np.ndarray:
    if image.shape[2] < 3:
        return np.zeros(image.shape[:2], bool)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return (g > 1.02 * r) & (g > 1.02 * b)


def date_change(rng: np.random.Generator, image: np.ndarray, field: np.ndarray, peak: float,
                data: np.ndarray | None = None) -> np.ndarray:
    """The look of another acquisition date: shadows of another sun, vegetation season, per-band gain
    and gamma, haze (values in DN; ``peak`` is the DN scale; the haze level is the mean of the ``data``
    pixels, all when None)."""
    out = image.copy()
    if rng.random() < 0.6:  # shadows cast by the field's relief for another sun
        az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(30, 70))
        shadow = cast_shadows(field.astype(np.float64) * rng.uniform(1.0, 3.0), az, el)
        shadow = cv2.GaussianBlur(shadow.astype(np.float32), (0, 0), 0.8)
        out *= (1 - shadow * rng.uniform(0.3, 0.6))[..., None]
    if rng.random() < 0.5:  # vegetation season: greener or browner
        veg = cv2.GaussianBlur(_vegetation(image).astype(np.float32), (0, 0), 1.0)[..., None]
        shift = np.array([rng.uniform(0.9, 1.35), rng.uniform(0.7, 1.1), rng.uniform(0.8, 1.05)][:out.shape[2]]
                         + [1.0] * max(0, out.shape[2] - 3), np.float32)
        out = out * (1 - veg) + out * shift * veg
    gain = rng.uniform(0.8, 1.25) * rng.uniform(0.92, 1.08, out.shape[2]).astype(np.float32)
    gamma = 2.0 ** rng.uniform(-0.3, 0.3)
    x = np.clip(out * gain / peak, 0, 1) ** gamma
    haze = rng.uniform(0, 0.15) if rng.random() < 0.5 else 0.0
    level = float(x.mean()) if data is None or not data.any() else float(x[data].mean())
    x = x * (1 - haze) + haze * level
    return (x * peak).astype(np.float32)


def sensor(rng: np.random.Generator, image: np.ndarray, peak: float) -> np.ndarray:
    sigma = rng.uniform(0.0, 1.0)
    out = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0.15 else image
    if out.ndim == 2:
        out = out[..., None]
    noise = rng.uniform(0, 0.012) * peak
    return np.clip(out + noise * rng.standard_normal(out.shape).astype(np.float32), 0, peak).astype(np.float32)


# -- the dataset -----------------------------------------------------------------------------------------
class _Source:
    def __init__(self, ident: str, image: np.ndarray, right: np.ndarray | None, disp: np.ndarray | None,
                 bit_depth: int) -> None:
        self.id, self.image, self.right, self.disp, self.bit_depth = ident, image, right, disp, bit_depth
        self._filled: np.ndarray | None = None

    @property
    def filled(self) -> np.ndarray:
        """The ground truth with its holes filled (computed once: every crop of the source reuses it)."""
        if self._filled is None:
            self._filled = fill_nearest(self.disp)
        return self._filled


def _chw(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(a.astype(np.float32), -1, 0)))


class RealTextureDataset(GeneratedDataset):
    """Pairs warped from real images (see the module docstring); sample i is a function of seed + i."""

    def __init__(self, sources: list[_Source], count: int, seed: int, *, size: int, spec: str,
                 field: str = "mix", max_disp: float = 40.0, vshift: float = 1.5, real: float = 0.0,
                 radiometry: bool = True, gt: bool = True) -> None:
        super().__init__(count, kind="realtex", spec=spec, nodata=None, gt=gt)
        self.sources, self.seed, self.size = sources, seed, size
        self.field, self.max_disp, self.vshift, self.real = field, float(max_disp), float(vshift), float(real)
        self.radiometry = radiometry
        self._probe = (sources[0].image.shape[2], sources[0].bit_depth)

    def domains(self):
        return [("realtex", "real")] * len(self)

    def source_ids(self) -> list[str]:
        return [s.id for s in self.sources]

    def load_raw(self, index: int) -> dict:
        return self.generate(self.seed + self.indices[index])

    def generate(self, seed: int) -> dict:
        rng = np.random.default_rng([seed, 41])
        src = self.sources[int(rng.integers(len(self.sources)))]
        labelled = [s for s in self.sources if s.disp is not None and s.right is not None]
        if self.real > 0 and labelled and rng.random() < self.real:
            return self._real_crop(rng, labelled[int(rng.integers(len(labelled)))], seed)
        return self._warped(rng, src, seed)

    def _crop_box(self, rng, src_shape, width_extra: int):
        h, w = src_shape
        s = self.size
        if h < s or w < s + width_extra:
            raise RsadaptError(f"{self.spec}: source images must be at least {s + width_extra}x{s} "
                               f"(size + margin), got {w}x{h}")
        return int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s - width_extra + 1))

    def _meta(self, src: _Source, seed: int, **extra) -> dict:
        return {"id": f"RT_{src.id}_{seed:08d}", "dataset": "realtex", "city": "realtex", "sensor": "real",
                "files": "", "bit_depth": int(src.bit_depth), "bands": int(src.image.shape[2]),
                "dtype": "float32", "nodata": float("nan"), "seed": int(seed), **extra}

    def _warped(self, rng, src: _Source, seed: int) -> dict:
        s, margin = self.size, warp_margin(self.max_disp)
        view = src.image
        mode = self.field
        use_gt = src.disp is not None and (mode == "gt" or (mode == "mix" and rng.random() < 0.4))
        if not use_gt and src.right is not None and rng.random() < 0.5:
            view = src.right  # the other view is real texture too
        top, left0 = self._crop_box(rng, view.shape[:2], 2 * margin)
        tex = view[top:top + s, left0:left0 + s + 2 * margin].astype(np.float32)
        # nodata texture (all bands 0, NaN / Inf) stays nodata in both views, without a label
        hole = ~(np.any(tex != 0, axis=-1) & np.all(np.isfinite(tex), axis=-1))
        if hole.any():
            tex[hole] = 0
        shape = (s, s + 2 * margin)
        if use_gt:
            field = gt_field(rng, src.disp[top:top + s, left0:left0 + s + 2 * margin], self.max_disp)
        else:
            field = synth_field(rng, shape, self.max_disp)
        peak = float(2 ** src.bit_depth - 1) if src.bit_depth <= 16 else float(max(tex.max(), 1.0))
        cols = margin + np.arange(s)
        warped = forward_warp(tex, field, cols, wall_gain=float(rng.uniform(0.45, 0.9)))
        left = tex[:, margin:margin + s]
        right = warped["right"]
        disp = field[:, margin:margin + s]
        occ = warped["occlusion"][:, margin:margin + s]
        dy = float(rng.uniform(-self.vshift, self.vshift)) if self.vshift > 0 else 0.0
        hole_left = hole[:, margin:margin + s] if hole.any() else None
        hole_right = (_sample_rows(hole.astype(np.float32)[..., None], warped["x_left"])[..., 0] > 0
                      if hole_left is not None else None)
        if self.radiometry:
            right = date_change(rng, right, warped["disp_right"], peak,
                                data=None if hole_right is None else ~hole_right)
            left = sensor(rng, left, peak)
            right = sensor(rng, right, peak)
        right = vertical_shift(right, dy)
        disp_right = warped["disp_right"]
        if hole_left is not None:
            hole_right = vertical_shift(hole_right.astype(np.float32)[..., None], dy)[..., 0] > 0
            left, right = np.where(hole_left[..., None], 0, left), np.where(hole_right[..., None], 0, right)
            disp = np.where(hole_left, np.nan, disp).astype(np.float32)
            disp_right = np.where(hole_right, np.nan, disp_right).astype(np.float32)
        sample = {"left": _chw(left), "right": _chw(right)}
        if self.gt:
            sample["disp"] = torch.from_numpy(np.ascontiguousarray(disp))[None]
            sample["disp_right"] = torch.from_numpy(disp_right)[None]
        sample["valid"] = (torch.ones((1, s, s), dtype=torch.bool) if hole_left is None
                           else torch.from_numpy(~hole_left)[None])
        sample["occlusion"] = torch.from_numpy(np.ascontiguousarray(occ))[None]
        sample["occlusion_right"] = torch.from_numpy(warped["wall"])[None]
        sample["meta"] = self._meta(src, seed, field="gt" if use_gt else "synth", vshift=dy)
        return sample

    def _real_crop(self, rng, src: _Source, seed: int) -> dict:
        s = self.size
        best = None
        for _ in range(8):  # tiles can be half nodata: draw crops until one holds enough LiDAR
            top, left0 = self._crop_box(rng, src.image.shape[:2], 0)
            share = float(np.isfinite(src.disp[top:top + s, left0:left0 + s]).mean())
            if best is None or share > best[0]:
                best = (share, top, left0)
            if share >= 0.25:
                break
        share, top, left0 = best  # else the crop with the most labels of those drawn
        if share == 0 and self.gt:  # not one label: a warped crop instead of a sample with nothing to learn
            return self._warped(rng, src, seed)
        box = (slice(top, top + s), slice(left0, left0 + s))
        disp = src.disp[box]
        # an approximate right-view disparity: the left LiDAR disparity warped z-ordered (so flips work);
        # warping the validity mask along says which right pixels come from a LiDAR sample
        warped = forward_warp(np.isfinite(disp).astype(np.float32)[..., None], src.filled[box])
        disp_right = np.where(warped["right"][..., 0] > 0.99, warped["disp_right"], np.nan).astype(np.float32)
        sample = {"left": _chw(src.image[box]), "right": _chw(src.right[box])}
        if self.gt:
            sample["disp"] = torch.from_numpy(np.ascontiguousarray(disp))[None]
            sample["disp_right"] = torch.from_numpy(disp_right)[None]
            sample["valid"] = torch.isfinite(sample["disp"])
        else:
            sample["valid"] = torch.ones((1, s, s), dtype=torch.bool)
        sample["occlusion"] = torch.zeros((1, s, s), dtype=torch.bool)
        sample["occlusion_right"] = torch.zeros((1, s, s), dtype=torch.bool)
        sample["meta"] = self._meta(src, int(rng.integers(2 ** 31)), field="real", vshift=0.0)
        return sample


def _load_sources(location: str, spec: str, *, only, exclude, bands, use_gt: bool) -> list[_Source]:
    from .openers import open_us3d
    from .spec import Options

    root = Path(location).expanduser()
    if not root.exists():
        raise RsadaptError(f"{spec}: {root} does not exist")
    sources: list[_Source] = []
    pairs = None
    if root.is_dir():
        opts = Options({} if bands is None else {"bands": bands}, spec)
        try:
            pairs = open_us3d(str(root), opts)
        except RsadaptError:
            pairs = None
    if pairs is not None and len(pairs):
        for i, rec in enumerate(pairs.records):
            if (only and rec.id.upper() not in only) or rec.id.upper() in exclude:
                continue
            sample = pairs.load_raw(i)
            left = sample["left"].numpy().transpose(1, 2, 0)
            right = sample["right"].numpy().transpose(1, 2, 0)
            disp = sample["disp"][0].numpy() if (use_gt and "disp" in sample) else None
            sources.append(_Source(rec.id, left, right, disp, int(sample["meta"]["bit_depth"])))
    else:
        from .files import read_image_data
        from .base import bit_depth_of

        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES
                                                      and "DSP" not in p.stem.upper())
        for p in files:
            ident = p.stem
            if (only and ident.upper() not in only) or ident.upper() in exclude:
                continue
            raw = read_image_data(p)  # a declared nodata becomes the 0 fill value
            sources.append(_Source(ident, raw.astype(np.float32), None, None, bit_depth_of(raw.dtype)))
    if not sources:
        raise RsadaptError(f"{spec}: no source image under {root} (after only/exclude)")
    return sources  # the caller checks that every source (of every folder) has the same band count


def _tile_set(value: str | None) -> set[str]:
    return {v.strip().upper() for v in value.split(",") if v.strip()} if value else set()


def open_realtex(location: str, opts) -> RealTextureDataset:
    """Options: ``size`` (crop, default 256), ``field`` (synth | gt | mix, default mix), ``max_disp``
    (|d| bound, default 40), ``vshift`` (max vertical offset of the right view in rows, default 1.5),
    ``real`` (probability of a real labelled crop, default 0), ``radiometry`` (0/1, default 1),
    ``only`` / ``exclude`` (comma lists of tile ids or image stems), ``lidar`` (0/1: read the sources'
    ground truth at all, default 1 — 0 for unlabelled targets), ``bands``."""
    parts = location.split(":")
    path, count, seed = parts[0], DEFAULT_COUNT, 0
    try:
        if len(parts) > 1 and parts[1]:
            count = int(parts[1])
        if len(parts) > 2 and parts[2]:
            seed = int(parts[2])
    except ValueError:
        raise RsadaptError(f"{opts.spec}: N and seed in {location!r} must be integers") from None
    if len(parts) > 3 or count < 1:
        raise RsadaptError(f"{opts.spec}: location must be PATH[:N][:seed] with N ≥ 1")
    size = opts.pop_int("size", DEFAULT_SIZE, minimum=32)
    field = (opts.pop("field") or "mix").lower()
    if field not in FIELDS:
        raise RsadaptError(f"{opts.spec}: field={field!r} must be one of {', '.join(FIELDS)}")
    max_disp = opts.pop_float("max_disp", 40.0)
    vshift = opts.pop_float("vshift", 1.5)
    real = opts.pop_float("real", 0.0)
    for key, value, lo, hi in (("max_disp", max_disp, 1, 512), ("vshift", vshift, 0, 8), ("real", real, 0, 1)):
        if not (lo <= value <= hi):
            raise RsadaptError(f"{opts.spec}: option {key}={value} must be in [{lo}, {hi}]")
    radiometry = opts.pop_bool("radiometry", True)
    use_gt = opts.pop_bool("lidar", True)
    only, exclude = _tile_set(opts.pop("only")), _tile_set(opts.pop("exclude"))
    bands = opts.pop("bands")
    opts.pop("nodata")
    sources = []
    for one in path.split("+"):  # PATH1+PATH2: texture sources from several folders (e.g. labelled + unlabelled)
        sources += _load_sources(one, opts.spec, only=only, exclude=exclude, bands=bands, use_gt=use_gt)
    counts = {s.image.shape[2] for s in sources}
    if len(counts) > 1:
        raise RsadaptError(f"{opts.spec}: source images differ in band count {sorted(counts)}; select bands with ?bands=")
    if field == "gt" and not any(s.disp is not None for s in sources):
        raise RsadaptError(f"{opts.spec}: field=gt needs sources with ground truth (a US3D-layout folder, lidar=1)")
    return RealTextureDataset(sources, count, seed, size=size, spec=opts.spec, field=field, max_disp=max_disp,
                              vshift=vshift, real=real, radiometry=radiometry)
