"""``rsadapt predict``: disparity GeoTIFFs of whole scenes, tiled with feathered blending."""
from __future__ import annotations

import json

from ..predict.geometry import check_tile_arguments  # noqa: F401  (re-exported: cmd_eval checks --tile with it)
from .cmd_eval import add_model_arguments


def register(sub) -> None:
    from ..predict import DEFAULT_OVERLAP, DEFAULT_TILE

    p = sub.add_parser("predict", help="predict disparity maps of whole scenes (tiled, bounded memory)")
    add_model_arguments(p)
    p.add_argument("--left", help="left image")
    p.add_argument("--right", help="right image")
    p.add_argument("--out", help="output float32 GeoTIFF (nodata -999)")
    p.add_argument("--right-out", metavar="DR.tif", help="also write the right-view disparity")
    p.add_argument("--batch", metavar="SPEC", help="folder with left/ right/, a list file of 'LEFT RIGHT' lines, "
                   "or a spec of a file-backed dataset (us3d:, folder:, list:, ...)")
    p.add_argument("--out-dir", metavar="DIR", help="output folder of --batch")
    p.add_argument("--right-view", action="store_true", help="with --batch: also write <stem>_disp_right.tif")
    p.add_argument("--tile", type=int, default=DEFAULT_TILE, help=f"tile size in px (default {DEFAULT_TILE})")
    p.add_argument("--overlap", type=_overlap, default=DEFAULT_OVERLAP,
                   help=f"tile overlap in px or 'auto' (default {DEFAULT_OVERLAP}); 3/8 of it must exceed the reach of "
                        "the tile border (receptive field + max|d|); 'auto' measures that reach on the model")
    p.add_argument("--blend", choices=("linear", "cosine"), default="linear", help="ramp of the blending weights")
    p.add_argument("--nodata", type=float, default=None, help="input nodata value (default: GDAL_NODATA tag; "
                   "all-zero pixels are always nodata)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _overlap(text: str):
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise __import__("argparse").ArgumentTypeError(f"--overlap must be an integer or 'auto', got {text!r}") from None


def run(args) -> int:
    from ..errors import RsadaptError
    from ..evaluate import resolve_model
    from ..evaluate.model_arg import check_device
    from ..io import image_info
    from ..io._common import existing_file
    from ..predict import auto_overlap, predict_batch, predict_scene
    from ..predict.scene import SceneOutputs, check_scene_outputs

    if args.batch:
        if not args.out_dir:
            raise RsadaptError("--batch needs --out-dir DIR")
        if args.left or args.right or args.out or args.right_out:
            raise RsadaptError("--batch replaces --left/--right/--out/--right-out (use --right-view); give one or the other")
    elif not (args.left and args.right and args.out):
        raise RsadaptError("predict needs --left L --right R --out D.tif (or --batch SPEC --out-dir DIR)")
    check_tile_arguments(args.tile, args.overlap)
    check_device(args.device)
    if not args.batch:  # refuse a missing input or an unwritable output before loading anything
        existing_file(args.left)
        existing_file(args.right)
        check_scene_outputs(args.left, args.right, SceneOutputs(args.out, args.right_out))
    in_chans = args.in_chans
    if in_chans is None and args.left:
        in_chans = image_info(args.left).bands
    model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                          in_chans=in_chans, device=args.device)
    overlap = auto_overlap(model, args.tile) if args.overlap == "auto" else args.overlap
    kwargs = dict(tile=args.tile, overlap=overlap, ramp=args.blend, device=args.device,
                  progress=False if args.quiet else None, nodata=args.nodata)
    if args.batch:
        results = predict_batch(model, args.batch, args.out_dir, right_view=args.right_view, **kwargs)
    else:
        results = [predict_scene(model, args.left, args.right, args.out, right_out=args.right_out, **kwargs)]
    for r in results:
        print(json.dumps(r))
    return 0
