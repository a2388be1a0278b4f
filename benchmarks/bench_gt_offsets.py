"""How far can a label-free pipeline go on the four shared tiles? Per-tile offsets between the images and
their LiDAR disparity, seen by every matcher alike (issue 21's accuracy goal).

    RSADAPT_ZOO_PATH=<user zoo with dsmnet.us3d, stereonet.us3d> python benchmarks/bench_gt_offsets.py

For each tile it prints the median signed error (prediction − LiDAR, px, on the labelled pixels) of
unrelated matchers:
- OpenCV SGBM (one fixed setting of bench_accuracy's grid, LR-checked: nothing learnt),
- rsadapt's LOTO fold model ``hmsmnet_lite.us3d`` (committed; never saw the tile),
- the authors' ``dsmnet.us3d`` and ``stereonet.us3d`` when they are in the user zoo (``rsadapt zoo import``),
the networks with ``valign``. When matchers trained differently, or not trained at all, agree on an offset,
the offset is in the pair or in its labels (a horizontal registration error of the LiDAR projection or of
the rectification), not in a model: an image pair alone cannot tell it from a constant disparity.

It then prints, for the best model, the EPE / D1 as scored and what they would be with each tile's own
median offset removed. That second figure reads the labels, so it is a diagnostic, never a result. It
also reports the share of integer-valued labels (quantised labels cost a continuous prediction about
0.25 px of EPE however good it is), and what label-free post-processing (medians, averaging in the
left-right consistent right-view prediction, vertical-flip averaging) does to the best model. One thread.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_accuracy as B  # noqa: E402

from rsadapt import zoo  # noqa: E402
from rsadapt.classic import sgbm  # noqa: E402
from rsadapt.errors import RsadaptError  # noqa: E402
from rsadapt.metrics import compute_metrics  # noqa: E402
from rsadapt.model_name import local_dir  # noqa: E402
from rsadapt.tta import predict_with_tta  # noqa: E402

LOTO_TAG = "hmsmnet_lite.us3d"
PUBLISHED = ("dsmnet.us3d", "stereonet.us3d")


def signed_offset(pred: np.ndarray, gt: np.ndarray) -> tuple[float, int]:
    """Median of pred − gt over pixels where both are finite, and how many there were."""
    ok = np.isfinite(gt) & np.isfinite(pred)
    return (float(np.median(pred[ok] - gt[ok])), int(ok.sum())) if ok.any() else (float("nan"), 0)


def debiased(pred: np.ndarray, gt: np.ndarray) -> dict:
    off, _ = signed_offset(pred, gt)
    return compute_metrics(pred - off, gt)


def main() -> int:
    tiles = B.shared_tiles_or_none("bench_gt_offsets")
    if tiles is None:
        return 2
    ids = [s["meta"]["id"] for s in tiles]
    preds: dict[str, dict[str, np.ndarray]] = {}

    setting = B.SGBM_GRID[0]
    preds["SGBM (fixed setting, LR-checked)"] = {
        s["meta"]["id"]: sgbm(B.hwc(s["left"]), B.hwc(s["right"]), B.SGBM_RANGE,
                              bit_depth=int(s["meta"]["bit_depth"]), **setting)[0] for s in tiles}
    folds = {t: B.LOTO_DIR / LOTO_TAG / t / "zero_shot" for t in ids}
    if all((p / "card.json").is_file() for p in folds.values()):
        preds[f"{LOTO_TAG} LOTO fold"] = {}
        for s in tiles:
            model = zoo.load_model(local_dir(folds[s["meta"]["id"]])).eval()
            preds[f"{LOTO_TAG} LOTO fold"][s["meta"]["id"]] = _predict(model, s)
    published = {}
    for tag in PUBLISHED:
        try:
            published[tag] = zoo.load_model(tag).eval()
        except RsadaptError as exc:
            print(f"(skipped {tag}: {exc})")
            continue
        preds[tag] = {s["meta"]["id"]: _predict(published[tag], s) for s in tiles}

    print("median signed error (prediction − LiDAR), px")
    print(f"{'matcher':40s} " + " ".join(f"{t:>16s}" for t in ids))
    for name, per_tile in preds.items():
        cells = [signed_offset(per_tile[s["meta"]["id"]], s["disp"][0].numpy())[0] for s in tiles]
        print(f"{name:40s} " + " ".join(f"{c:+16.2f}" for c in cells))
    gt_int = [float(np.mean(np.abs(g - np.round(g)) < 1e-6)) for g in
              (s["disp"][0].numpy()[np.isfinite(s["disp"][0].numpy())] for s in tiles)]
    print(f"{'integer-valued labels (share)':40s} " + " ".join(f"{c:16.3f}" for c in gt_int))

    best = min(preds, key=lambda n: np.mean([compute_metrics(preds[n][t], s["disp"][0].numpy())["epe"]
                                             for t, s in zip(ids, tiles)]))
    print(f"\n{best}: as scored / with each tile's own median offset removed (reads the labels: diagnostic only)")
    print(f"{'tile':18s} {'EPE':>7s} {'D1 %':>6s} {'EPE':>7s} {'D1 %':>6s}")
    rows = []
    for t, s in zip(ids, tiles):
        gt = s["disp"][0].numpy()
        a, b = compute_metrics(preds[best][t], gt), debiased(preds[best][t], gt)
        rows.append((a["epe"], a["d1_abs3"], b["epe"], b["d1_abs3"]))
        print(f"{t:18s} {a['epe']:7.3f} {100 * a['d1_abs3']:6.2f} {b['epe']:7.3f} {100 * b['d1_abs3']:6.2f}")
    m = np.mean(rows, axis=0)
    print(f"{'image mean':18s} {m[0]:7.3f} {100 * m[1]:6.2f} {m[2]:7.3f} {100 * m[3]:6.2f}")
    if best in published:
        post_processing(published[best], best, tiles, preds[best])
    return 0


def post_processing(model, name: str, tiles, predicted: dict[str, np.ndarray]) -> None:
    """Label-free post-processing of the best model's valign prediction (``predicted``): does any of it
    close the gap?"""
    import cv2

    from rsadapt.tta import align_right

    def lr_average(dl, dr, threshold=1.0):
        h, w = dl.shape
        xs = (np.arange(w, dtype=np.float32)[None] - dl).astype(np.float32)
        ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
        back = cv2.remap(dr.astype(np.float32), xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.where(np.abs(back - dl) < threshold, 0.5 * (dl + back), dl)

    variants = {k: {} for k in ("as predicted", "3×3 median", "5×5 median", "+ LR-consistent right view", "+ vflip")}
    for s in tiles:
        t = s["meta"]["id"]
        left = s["left"][None].float()
        right, _ = align_right(model, left, s["right"][None].float(), int(s["meta"]["bit_depth"]))
        dl = predicted[t]
        with torch.inference_mode():
            dr = model.predict_right(left, right).disparity[0, 0].numpy()
            dv = torch.flip(model(torch.flip(left, (-2,)), torch.flip(right, (-2,))).disparity, (-2,))[0, 0].numpy()
        variants["as predicted"][t] = dl
        variants["3×3 median"][t] = cv2.medianBlur(dl.astype(np.float32), 3)
        variants["5×5 median"][t] = cv2.medianBlur(dl.astype(np.float32), 5)
        variants["+ LR-consistent right view"][t] = lr_average(dl, dr)
        variants["+ vflip"][t] = 0.5 * (dl + dv)
    print(f"\n{name} + valign, label-free post-processing (image mean)")
    for label, per_tile in variants.items():
        r = B.score(per_tile, tiles)["image_mean"]
        print(f"{label:30s} {r['epe']:7.3f} {100 * r['d1_abs3']:6.2f}")


def _predict(model, s) -> np.ndarray:
    with torch.inference_mode():
        d = predict_with_tta(model, s["left"][None].float(), s["right"][None].float(), ("valign",))
    return d[0, 0].numpy()


if __name__ == "__main__":
    raise SystemExit(main())
