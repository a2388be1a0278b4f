"""``rsadapt predict``: disparity GeoTIFFs of whole scenes, tiled with feathered blending.

Under ``torchrun --nproc_per_node N -m rsadapt predict ... --out-dir DIR`` the work is shared by the ranks
(scenes of a ``--batch``, bands of tile rows of one ``--left/--right`` scene) and recorded in a ledger in
DIR, so a rerun redoes only what is not done (:mod:`rsadapt.predict.distributed`). The output flags
(``--out``, ``--right-out``/``--right-view``, ``--confidence``, ``--validity``...) come from the outputs table
:data:`rsadapt.predict.outputs.OUTPUTS`.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ..predict.geometry import check_tile_arguments
from .common import add_model_arguments


def register(sub) -> None:
    from ..predict import DEFAULT_TILE
    from ..predict.outputs import OUTPUTS

    p = sub.add_parser("predict", help="predict disparity maps of whole scenes (tiled, bounded memory; "
                       "torchrun shares batches and large scenes between processes)")
    add_model_arguments(p)
    for action in p._actions:
        if action.dest == "disp_range":  # predict checks the range against the scene
            action.help = ("range of a bare architecture; each end at most the scene's width in magnitude "
                           "(-W <= DMIN, DMAX <= W: a disparity beyond ±W maps every pixel off the other view)")
    p.add_argument("--left", help="left image")
    p.add_argument("--right", help="right image")
    for o in OUTPUTS.values():  # a path; with --out-dir a flag without one, unless the output has a flag of its own
        optional_path = {} if _path_only(o) else {"nargs": "?", "const": ""}
        p.add_argument(o.flag, metavar=o.metavar, help=o.help, **optional_path)
    p.add_argument("--lr-threshold", type=float, default=1.0, metavar="PX",
                   help="left-right check tolerance in px (default 1)")
    p.add_argument("--batch", metavar="SPEC", help="folder with left/ right/, a list file of 'LEFT RIGHT' lines, "
                   "or a spec of a file-backed dataset (us3d:, folder:, list:, ...)")
    p.add_argument("--out-dir", metavar="DIR", help="output folder of --batch, or of one scene (DIR/<stem>_disp.tif); "
                   "holds the ledger that makes a rerun resume")
    for o in OUTPUTS.values():
        if o.dir_flag:
            p.add_argument(o.dir_flag, action="store_true", help=o.dir_help)
    p.add_argument("--tile", type=int, default=DEFAULT_TILE, help=f"tile size in px (default {DEFAULT_TILE})")
    p.add_argument("--overlap", type=_overlap, default="auto",
                   help="tile overlap in px or 'auto' (default: auto, which measures on the model how far the tile "
                        "border reaches, receptive field + max|d|, when the scene needs several tiles); 3/8 of it "
                        "must exceed that reach; 0 only where one tile covers the scene")
    p.add_argument("--blend", choices=("linear", "cosine"), default="linear", help="ramp of the blending weights")
    p.add_argument("--nodata", type=float, default=None, help="input nodata value (default: GDAL_NODATA tag; "
                   "all-zero pixels are always nodata)")
    p.add_argument("--tta", metavar="STEPS", help="test-time steps per tile, comma list of valign (label-free vertical "
                   "re-alignment: each tile's own offset), vflip, lrfill (see rsadapt eval --tta)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, progress lines or summary (neither "
                   "the JSON lines on stdout nor the summary on stderr); warnings and errors still print")
    p.set_defaults(func=run)


def _path_only(output) -> bool:
    """``--out`` and the outputs with an ``--out-dir`` flag of their own (``--right-out``) take a path only."""
    from ..predict.outputs import PRIMARY

    return output.name == PRIMARY or bool(output.dir_flag)


def _optional_outputs():
    from ..predict.outputs import OUTPUTS, PRIMARY

    return [o for o in OUTPUTS.values() if o.name != PRIMARY]


def _overlap(text: str):
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise __import__("argparse").ArgumentTypeError(f"--overlap must be an integer or 'auto', got {text!r}") from None


def _check_arguments(args) -> None:
    from ..errors import RsadaptError
    from ..predict.outputs import OUTPUTS

    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    optional = _optional_outputs()
    if args.batch:
        if not args.out_dir:
            raise RsadaptError("--batch needs --out-dir DIR")
        paths = [o for o in OUTPUTS.values() if _path_only(o)]
        if args.left or args.right or any(getattr(args, o.dest) for o in paths):
            raise RsadaptError(f"--batch replaces --left/--right/{'/'.join(o.flag for o in paths)} (use "
                               f"{', '.join(o.dir_flag for o in paths if o.dir_flag)}); give one or the other")
    elif not (args.left and args.right and (args.out or args.out_dir)):
        raise RsadaptError("predict needs --left L --right R --out D.tif (or --out-dir DIR, or --batch SPEC --out-dir DIR)")
    elif args.out and args.out_dir:
        raise RsadaptError("give --out D.tif or --out-dir DIR for one scene, not both")
    elif args.out and world > 1:
        raise RsadaptError(f"under torchrun (WORLD_SIZE={world}) one scene is written with --out-dir DIR (its ledger "
                           f"and bands live there) instead of --out {args.out}")
    if args.out_dir:
        for o in optional:
            value = getattr(args, o.dest)
            if value and o.dir_flag:
                raise RsadaptError(f"with --out-dir, use {o.dir_flag} instead of {o.flag}")
            if value:
                raise RsadaptError(f"with --out-dir, {o.flag} takes no path (it writes DIR/<stem>{o.suffix}), "
                                   f"got {value}")
    else:
        for o in optional:
            if not o.dir_flag and getattr(args, o.dest) == "":
                raise RsadaptError(f"{o.flag} needs an output path with --out (e.g. {o.flag} X.tif)")
        for o in optional:
            if o.dir_flag and getattr(args, o.dir_dest):
                raise RsadaptError(f"{o.dir_flag} goes with --out-dir; with --out use {o.flag} {o.metavar}")
    from ..tta import parse_steps

    args.tta = parse_steps(args.tta)  # a bad step fails before any work
    if not (args.lr_threshold >= 0):
        raise RsadaptError(f"--lr-threshold must be a number of pixels >= 0, got {args.lr_threshold}")
    check_tile_arguments(args.tile, args.overlap, allow_zero=True)  # 0: checked against the scene (_scene_checks)


def _scene_sizes(args, jobs) -> list[tuple[str, int, int]]:
    """``(left image, height, width)`` of the scene or of every scene of the batch whose header reads (a
    broken scene fails, and is reported, when its turn comes)."""
    from ..io import image_info

    if jobs is None:
        info = image_info(args.left)
        return [(str(args.left), int(info.height), int(info.width))]
    sizes = []
    for job in jobs:
        try:
            info = image_info(job.left)
        except Exception:  # noqa: BLE001
            continue
        sizes.append((str(job.left), int(info.height), int(info.width)))
    return sizes


def _scene_checks(args, model, sizes) -> None:
    """What needs the scenes' sizes and the model, before any tile: a --disp-range wider than a scene,
    --overlap 0 where a scene needs more than one tile, and (one scene) two views in different CRSs."""
    from ..predict.geometry import check_range_width, check_zero_overlap, model_divisor
    from ..predict.scene import check_georef_pair

    if not args.batch:
        check_georef_pair(args.left, args.right)
    if args.disp_range is not None:
        for name, _, w in sizes:
            check_range_width(args.disp_range, w, what=f"the scene {name}")
    if args.overlap == 0:
        check_zero_overlap(args.tile, sizes, model_divisor(model))


def run(args) -> int:
    from ..io import image_info
    from ..io._common import existing_file
    from ..predict import predict_scene
    from ..predict.geometry import resolve_overlap
    from ..predict.lease import FolderLease, output_folders
    from ..predict.outputs import SceneOutputs, check_scene_outputs
    from ..predict.scene import check_scene_disk
    from ..resolver import check_device, resolve_model

    _check_arguments(args)
    check_device(args.device)
    jobs = None
    outputs = None
    if args.batch:
        from ..predict.batch import plan_batch

        jobs = plan_batch(args.batch, args.out_dir, **_products(args))  # every clash refused before any work
    else:  # refuse a missing input or an unwritable output before loading anything
        existing_file(args.left)
        existing_file(args.right)
        if args.out:
            outputs = SceneOutputs(Path(args.out), **{o.name: Path(getattr(args, o.dest)) for o in _optional_outputs()
                                                      if getattr(args, o.dest)})
            with FolderLease(output_folders(p for _, p in outputs.items())):  # its probe files are live
                check_scene_outputs(args.left, args.right, outputs)
    in_chans = args.in_chans
    if in_chans is None and args.left:
        in_chans = image_info(args.left).bands
    sizes = _scene_sizes(args, jobs)
    if outputs is not None:  # the free disk against the scene's buffers, before the model is even loaded
        check_scene_disk(outputs, sizes[0][1], sizes[0][2], args.left, warn=False)  # predict_scene warns
    if args.out:
        model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                              in_chans=in_chans, device=args.device)
        _scene_checks(args, model, sizes)
        overlap = resolve_overlap(model, args.tile, args.overlap, [s[1:] for s in sizes])
        result = predict_scene(model, args.left, args.right, args.out, **outputs.keywords(), tile=args.tile,
                               overlap=overlap, ramp=args.blend, device=args.device,
                               progress=False if args.quiet else None, nodata=args.nodata,
                               lr_threshold=args.lr_threshold, tta=args.tta)
        if not args.quiet:
            print(json.dumps(result))
        return 0
    return _run_shared(args, jobs, in_chans, sizes)


def _products(args) -> dict[str, bool]:
    """The outputs asked for with --out-dir / --batch, by selector (``right_view``, ``confidence``, ...)."""
    return {o.selector: bool(getattr(args, o.dir_dest)) if o.dir_flag else getattr(args, o.dest) is not None
            for o in _optional_outputs()}


def _run_shared(args, jobs, in_chans, sizes) -> int:
    """--batch or one scene with --out-dir: the ledger engine, over the torchrun ranks when there are some."""
    from ..parallel import process_group
    from ..predict.bands import run_scene_bands
    from ..predict.batch import SceneJob, scene_outputs
    from ..predict.dealing import run_batch
    from ..predict.distributed import RunSettings
    from ..predict.geometry import resolve_overlap
    from ..predict.ledger import config_key
    from ..predict.outputs import check_scene_outputs
    from ..resolver import resolve_model

    ctx, device = process_group(args.device)
    try:
        model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                              in_chans=in_chans, device=device)
        _scene_checks(args, model, sizes)
        overlap = resolve_overlap(model, args.tile, args.overlap, [s[1:] for s in sizes], warn=ctx.is_main)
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
    if not args.quiet:
        for result in summary.get("results", []):
            print(json.dumps(result))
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
