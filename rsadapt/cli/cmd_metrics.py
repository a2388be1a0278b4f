"""``rsadapt metrics --pred FILE --gt FILE``: signed disparity metrics of one prediction.

Ground-truth validity: finite, not ``--nodata`` and, when given, inside ``--disp-range`` [dmin, dmax).
Without ``--nodata`` the gt's GDAL_NODATA tag is used when present (NaN/±inf are always invalid). The
prediction's own GDAL_NODATA / non-finite pixels count as "no answer": bad pixels, left out of EPE/RMSE.
Negative values must be glued to their flag for non-numeric words: ``--nodata=-inf``.
"""
from __future__ import annotations

import json
import math

from ..errors import RsadaptError


def register(sub) -> None:
    p = sub.add_parser("metrics", help="EPE, D1, bad-N, RMSE of a predicted disparity against ground truth")
    p.add_argument("--pred", required=True, metavar="FILE", help="predicted disparity (TIFF, PFM, KITTI PNG, NPZ)")
    p.add_argument("--gt", required=True, metavar="FILE", help="ground-truth disparity")
    p.add_argument("--nodata", default=None, metavar="V",
                   help="gt nodata value: a number, nan, inf or -inf (default: the gt's GDAL_NODATA tag)")
    p.add_argument("--disp-range", nargs=2, default=None, metavar=("DMIN", "DMAX"),
                   help="evaluate only gt inside [DMIN, DMAX)")
    p.add_argument("--json", action="store_true", help="print JSON (fractions in [0, 1])")
    p.set_defaults(func=run)


def parse_number(text: str, what: str) -> float:
    """A float from the command line (``-999``, ``0.5``, ``nan``, ``inf``, ``-inf``), or an error naming it."""
    try:
        return float(str(text).strip())
    except ValueError:
        raise RsadaptError(f"{what} {text!r} is not a number (use a number, nan, inf or -inf)") from None


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


# Sentinels the common satellite and stereo releases use for missing ground truth.
_COMMON_SENTINELS = (-999.0, -9999.0, -32768.0)


def _warn_undeclared_nodata(path, gt) -> None:
    """The shared US3D truth carries no GDAL_NODATA tag: scoring its −999 pixels as disparities gives a
    meaningless EPE, so say so (0 is a valid disparity and is never assumed to be nodata)."""
    import sys

    import numpy as np

    for value in _COMMON_SENTINELS:
        count = int(np.count_nonzero(gt == value))
        if count:
            print(f"rsadapt: warning: {path} has {count} pixels equal to {value:g} and no declared nodata; "
                  f"pass --nodata {value:g} if they are missing data", file=sys.stderr)


def run(args) -> int:
    from ..io import read_disparity
    from ..metrics import compute_metrics, format_metrics

    nodata = None if args.nodata is None else parse_number(args.nodata, "--nodata")
    disp_range = None
    if args.disp_range is not None:
        disp_range = tuple(parse_number(v, "--disp-range value") for v in args.disp_range)
        if not disp_range[0] < disp_range[1]:
            raise RsadaptError(f"--disp-range {args.disp_range[0]} {args.disp_range[1]}: DMIN must be < DMAX")
    gt = read_disparity(args.gt, nodata=nodata)
    pred = read_disparity(args.pred)
    if pred.shape != gt.shape:
        raise RsadaptError(f"size mismatch: --pred {args.pred} is {pred.shape[0]}x{pred.shape[1]}, "
                           f"--gt {args.gt} is {gt.shape[0]}x{gt.shape[1]}")
    if nodata is None:
        _warn_undeclared_nodata(args.gt, gt)
    metrics = compute_metrics(pred, gt, disp_range=disp_range)  # gt nodata already NaN
    if not metrics["n_pixels"]:
        import sys

        where = " inside --disp-range" if disp_range else ""
        print(f"rsadapt: warning: {args.gt}: no valid ground-truth pixel{where} (all nodata); the metrics are "
              f"undefined (NaN)", file=sys.stderr)
    if args.json:
        doc = {"pred": str(args.pred), "gt": str(args.gt), "nodata": _json_safe(nodata),
               "disp_range": list(disp_range) if disp_range else None,
               "metrics": {k: _json_safe(v) for k, v in metrics.items()}}
        print(json.dumps(doc, indent=2))
        return 0
    print(format_metrics(metrics))
    return 0
