"""Regenerate docs/img/gallery.png: one generated WorldView-3-like pair per region preset with its
signed left disparity, beside a real US3D tile from ../shared/data (when present).

    python docs/make_gallery.py [--out docs/img/gallery.png] [--size 384]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from rsadapt.data.synth import REGIONS, generate_pair

ROOT = Path(__file__).resolve().parents[1]
US3D_TILE = ROOT / ".." / "shared" / "data" / "us3d-jax"


def to_rgb8(img: np.ndarray, bit_depth: int) -> np.ndarray:
    img = img.astype(np.float32)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, 2)
    if bit_depth > 8:  # stretch like a viewer does: 1–99 % percentiles
        lo, hi = np.percentile(img, [1, 99])
        img = (img - lo) / max(hi - lo, 1) * 255
    return np.clip(img[..., :3], 0, 255).astype(np.uint8)


def colour_disparity(disp: np.ndarray, bound: float) -> np.ndarray:
    """Signed disparity in a diverging map (blue < 0 < red), nodata black."""
    t = np.clip((disp + bound) / (2 * bound), 0, 1)
    rgb = cv2.applyColorMap((np.nan_to_num(t, nan=0.5) * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    rgb = rgb.copy()
    rgb[~np.isfinite(disp)] = 0
    return rgb


def label(tile: np.ndarray, text: str) -> np.ndarray:
    tile = tile.copy()
    cv2.rectangle(tile, (0, 0), (8 + 8 * len(text), 20), (0, 0, 0), -1)
    cv2.putText(tile, text, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def row(left, right, disp, name, show: int) -> np.ndarray:
    bound = max(4.0, float(np.nanpercentile(np.abs(disp), 99)))
    tiles = [cv2.resize(t, (show, show), interpolation=cv2.INTER_AREA) for t in (left, right)]
    d = cv2.resize(colour_disparity(disp, bound), (show, show), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([label(tiles[0], f"{name}: left"), label(tiles[1], "right"),
                           label(d, f"disparity +-{bound:.0f} px")], 1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "img" / "gallery.png"))
    parser.add_argument("--size", type=int, default=384)
    parser.add_argument("--show", type=int, default=256)
    args = parser.parse_args(argv)
    rows = []
    if US3D_TILE.is_dir():
        import rsadapt

        s = rsadapt.load_dataset(f"us3d:{US3D_TILE}?crop={args.size}")[0]
        left = s["left"].permute(1, 2, 0).numpy().astype(np.uint8)
        right = s["right"].permute(1, 2, 0).numpy().astype(np.uint8)
        rows.append(row(left, right, s["disp"][0].numpy(), f"real US3D {s['meta']['id']}", args.show))
    for i, region in enumerate(REGIONS):
        p = generate_pair(region, "wv3", args.size, seed=10 + i)
        rows.append(row(to_rgb8(p.left, 8), to_rgb8(p.right, 8), p.disp, f"synth {region}+wv3", args.show))
    grid = np.concatenate(rows, 0)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(args.out, grid[..., ::-1])
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]})")


if __name__ == "__main__":
    main()
