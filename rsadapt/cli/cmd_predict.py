"""``rsadapt predict``: disparity GeoTIFFs of whole scenes, tiled with feathered blending.

Under ``torchrun --nproc_per_node N -m rsadapt predict ... --out-dir DIR`` the work is shared by the ranks
(scenes of a ``--batch``, bands of tile rows of one ``--left/--right`` scene) and recorded in a ledger in
DIR, so a rerun redoes only what is not done (:mod:`rsadapt.predict.distributed`).
"""
from __future__ import annotations

import json
import os
import sys

from .model_args import add_model_arguments, check_tile_arguments


def register(sub) -> None:
    from ..predict import DEFAULT_OVERLAP, DEFAULT_TILE

    p = sub.add_parser("predict", help="predict disparity maps of whole scenes (tiled, bounded memory; "
                       "torchrun shares batches and large scenes between processes)")
    add_model_arguments(p)
    p.add_argument("--left", help="left image")
    p.add_argument("--right", help="right image")
    p.add_argument("--out", help="output float32 GeoTIFF (nodata -999)")
    p.add_argument("--right-out", metavar="DR.tif", help="also write the right-view disparity")
    p.add_argument("--confidence", metavar="C.tif", nargs="?", const="",
                   help="also write the confidence map (float32 in [0, 1], from the left-right check and the "
                        "network's own confidence); with --out-dir / --batch a flag: DIR/<stem>_confidence.tif")
    p.add_argument("--validity", metavar="V.tif", nargs="?", const="",
                   help="also write the validity bitmask (uint8: 1 nodata, 2 out of range, 4 left-right "
                        "inconsistent, 8 occluded; 0 = valid); with --out-dir / --batch a flag")
    p.add_argument("--lr-threshold", type=float, default=1.0, metavar="PX",
                   help="left-right check tolerance in px (default 1)")
    p.add_argument("--batch", metavar="SPEC", help="folder with left/ right/, a list file of 'LEFT RIGHT' lines, "
                   "or a spec of a file-backed dataset (us3d:, folder:, list:, ...)")
    p.add_argument("--out-dir", metavar="DIR", help="output folder of --batch, or of one scene (DIR/<stem>_disp.tif); "
                   "holds the ledger that makes a rerun resume")
    p.add_argument("--right-view", action="store_true", help="with --out-dir: also write <stem>_disp_right.tif")
    p.add_argument("--tile", type=int, default=DEFAULT_TILE, help=f"tile size in px (default {DEFAULT_TILE})")
    p.add_argument("--overlap", type=_overlap, default=DEFAULT_OVERLAP,
                   help=f"tile overlap in px or 'auto' (default {DEFAULT_OVERLAP}); 3/8 of it must exceed the reach of "
                        "the tile border (receptive field + max|d|); 'auto' measures that reach on the model")
    p.add_argument("--blend", choices=("linear", "cosine"), default="linear", help="ramp of the blending weights")
    p.add_argument("--nodata", type=float, default=None, help="input nodata value (default: GDAL_NODATA tag; "
                   "all-zero pixels are always nodata)")
    p.add_argument("--tta", metavar="STEPS", help="test-time steps per tile, comma list of valign (label-free vertical "
                   "re-alignment: each tile's own offset), vflip, lrfill (see rsadapt eval --tta)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, progress lines or summary")
    p.set_defaults(func=run)


def _overlap(text: str):
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise __import__("argparse").ArgumentTypeError(f"--overlap must be an integer or 'auto', got {text!r}") from None


def _check_arguments(args) -> None:
    from ..errors import RsadaptError

    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if args.batch:
        if not args.out_dir:
            raise RsadaptError("--batch needs --out-dir DIR")
        if args.left or args.right or args.out or args.right_out:
            raise RsadaptError("--batch replaces --left/--right/--out/--right-out (use --right-view); give one or the other")
    elif not (args.left and args.right and (args.out or args.out_dir)):
        raise RsadaptError("predict needs --left L --right R --out D.tif (or --out-dir DIR, or --batch SPEC --out-dir DIR)")
    elif args.out and args.out_dir:
        raise RsadaptError("give --out D.tif or --out-dir DIR for one scene, not both")
    elif args.out and world > 1:
        raise RsadaptError(f"under torchrun (WORLD_SIZE={world}) one scene is written with --out-dir DIR (its ledger "
                           f"and bands live there) instead of --out {args.out}")
    if args.out_dir:
        if args.right_out:
            raise RsadaptError("with --out-dir, use --right-view instead of --right-out")
        for flag, value in (("--confidence", args.confidence), ("--validity", args.validity)):
            if value:
                raise RsadaptError(f"with --out-dir, {flag} takes no path (it writes DIR/<stem>_{flag[2:]}.tif), "
                                   f"got {value}")
    else:
        for flag, value in (("--confidence", args.confidence), ("--validity", args.validity)):
            if value == "":
                raise RsadaptError(f"{flag} needs an output path with --out (e.g. {flag} X.tif)")
        if args.right_view:
            raise RsadaptError("--right-view goes with --out-dir; with --out use --right-out DR.tif")
    from ..tta import parse_steps

    args.tta = parse_steps(args.tta)  # a bad step fails before any work
    if not (args.lr_threshold >= 0):
        raise RsadaptError(f"--lr-threshold must be a number of pixels >= 0, got {args.lr_threshold}")
    check_tile_arguments(args.tile, args.overlap)


def run(args) -> int:
    from ..evaluate import resolve_model
    from ..evaluate.model_arg import check_device
    from ..io import image_info
    from ..io._common import existing_file
    from ..predict import auto_overlap, predict_scene
    from ..predict.scene import SceneOutputs, check_scene_outputs

    _check_arguments(args)
    check_device(args.device)
    jobs = None
    if args.batch:
        from ..predict.batch import plan_batch

        jobs = plan_batch(args.batch, args.out_dir, **_products(args))  # every clash refused before any work
    else:  # refuse a missing input or an unwritable output before loading anything
        existing_file(args.left)
        existing_file(args.right)
        if args.out:
            check_scene_outputs(args.left, args.right, SceneOutputs(args.out, args.right_out, args.confidence or None,
                                                                    args.validity or None))
    in_chans = args.in_chans
    if in_chans is None and args.left:
        in_chans = image_info(args.left).bands
    if args.out:
        model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                              in_chans=in_chans, device=args.device)
        overlap = auto_overlap(model, args.tile) if args.overlap == "auto" else args.overlap
        result = predict_scene(model, args.left, args.right, args.out, right_out=args.right_out,
                               confidence_out=args.confidence or None, validity_out=args.validity or None,
                               tile=args.tile, overlap=overlap, ramp=args.blend, device=args.device,
                               progress=False if args.quiet else None, nodata=args.nodata,
                               lr_threshold=args.lr_threshold, tta=args.tta)
        print(json.dumps(result))
        return 0
    return _run_shared(args, jobs, in_chans)


def _products(args) -> dict[str, bool]:
    return {"right_view": bool(args.right_view), "confidence": args.confidence is not None,
            "validity": args.validity is not None}


def _run_shared(args, jobs, in_chans) -> int:
    """--batch or one scene with --out-dir: the ledger engine, over the torchrun ranks when there are some."""
    from pathlib import Path

    from ..evaluate import resolve_model
    from ..predict import auto_overlap
    from ..predict.batch import SceneJob, scene_outputs
    from ..predict.distributed import RunSettings, process_group, run_batch, run_scene_bands
    from ..predict.ledger import config_key
    from ..predict.scene import check_scene_outputs

    ctx, device = process_group(args.device)
    try:
        model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                              in_chans=in_chans, device=device)
        overlap = auto_overlap(model, args.tile, warn=ctx.is_main) if args.overlap == "auto" else args.overlap
        settings = RunSettings(tile=args.tile, overlap=overlap, ramp=args.blend, nodata=args.nodata,
                               lr_threshold=args.lr_threshold, device=device, progress=not args.quiet, tta=args.tta)
        config = config_key(model, **settings.ledger_settings(), **_products(args))
        if jobs is not None:
            summary = run_batch(model, jobs, args.out_dir, settings, ctx, config)
        else:
            left = Path(args.left)
            job = SceneJob(left.stem, left, Path(args.right), scene_outputs(Path(args.out_dir), left.stem,
                                                                            **_products(args)))
            if os.path.isdir(args.out_dir):
                check_scene_outputs(job.left, job.right, job.outputs)
            summary = run_scene_bands(model, job, args.out_dir, settings, ctx, config)
    finally:
        ctx.close()
    if not ctx.is_main:
        return 0
    for result in summary.get("results", []):
        print(json.dumps(result))
    if not args.quiet:
        _print_summary(summary, args.out_dir)
    return 1 if summary.get("failed") else 0


def _print_summary(s: dict, out_dir) -> None:
    if "bands" in s:
        what = (f"1 scene in {s['bands']} band(s): {s['predicted_bands']} predicted, {s['skipped_bands']} done before"
                + (f", {s['failed']} failed" if s["failed"] else ""))
    else:
        what = (f"{s['scenes']} scene(s): {s['predicted']} predicted, {s['skipped']} done before"
                + (f", {s['failed']} failed" if s["failed"] else ""))
    print(f"rsadapt: {what}; {s['mpx']:.1f} Mpx in {s['seconds']:.1f} s = {s['mpx_per_s']:.2f} Mpx/s over "
          f"{s['processes']} process(es); ledger in {os.path.join(out_dir, 'ledger')}", file=sys.stderr)
