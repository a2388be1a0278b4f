"""``rsadapt export``: a model as one ONNX (or TorchScript) graph, raw images in, disparity in pixels out."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("export", help="export a model for deployment (ONNX, TorchScript): raw images in, "
                                      "disparity in full-resolution pixels out")
    p.add_argument("--model", required=True, help="zoo tag, local-dir:DIR, DIR, or an architecture name "
                   "(untrained; needs --disp-range and --normalization)")
    p.add_argument("--disp-range", nargs=2, type=int, metavar=("DMIN", "DMAX"), help="range of a bare architecture")
    p.add_argument("--normalization", choices=("image", "none"), help="normalisation of a bare architecture")
    p.add_argument("--in-chans", type=int, help="bands of a bare architecture (default 3)")
    p.add_argument("--format", choices=("onnx", "torchscript"), default="onnx", help="graph format (default onnx)")
    p.add_argument("--size", nargs=2, type=int, required=True, metavar=("H", "W"),
                   help="example input size; the graph's fixed size where the network pins it")
    shape = p.add_mutually_exclusive_group()
    shape.add_argument("--dynamic", dest="dynamic", action="store_true", default=None,
                       help="require dynamic height/width (error if the network pins the size)")
    shape.add_argument("--static", dest="dynamic", action="store_false", help="export the fixed --size only")
    p.add_argument("--no-check", action="store_true",
                   help="skip the onnxruntime-vs-torch check (by default the export is refused when they differ "
                        "by more than --tolerance px)")
    p.add_argument("--tolerance", type=float, default=1e-3, help="largest accepted |onnxruntime - torch| in px "
                                                                  "(default 1e-3)")
    p.add_argument("--out", required=True, help="output file (.onnx or .pt)")
    p.set_defaults(func=run)


def run(args) -> int:
    import os

    from ..errors import RsadaptError
    from ..resolver import resolve_model
    from ..utils import check_output, make_temp_beside, output_error

    h, w = args.size
    if h < 8 or w < 8:
        raise RsadaptError(f"--size must be at least 8 8 pixels, got {h} {w}")
    if not (args.tolerance > 0):
        raise RsadaptError(f"--tolerance must be a positive number of pixels, got {args.tolerance}")
    if args.in_chans is not None and args.in_chans < 1:  # 0 is not "the default"
        raise RsadaptError(f"--in-chans must be a positive number of bands, got {args.in_chans}")
    if args.format == "torchscript" and args.dynamic:
        raise RsadaptError("--format torchscript is traced at the fixed --size; --dynamic needs --format onnx")
    check_output(args.out, what="--out")
    model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                          in_chans=args.in_chans, device="cpu")
    from .. import export

    if args.format == "onnx" and args.dynamic:
        export.refuse_pinned_size(model)  # before any tracing: it would only find the same
    export.check_memory(model, h, w)  # before the example pair is allocated
    try:
        fd, tmp = make_temp_beside(args.out)  # the check runs on the new file; an old --out stays until it passes
    except OSError as exc:
        raise output_error(args.out, exc, what="--out") from None
    os.close(fd)
    try:
        if args.format == "onnx":
            info = export.export_onnx(model, tmp, height=h, width=w, dynamic=args.dynamic, name=args.out)
            if not args.no_check:
                sizes = [(h, w)] + ([export.second_size(h, w)] if info["dynamic"] else [])
                diffs = export.onnx_max_difference(tmp, model, sizes)
                info["max_abs_diff_px"] = diffs
        else:
            info = export.export_torchscript(model, tmp, height=h, width=w, name=args.out)
            if not args.no_check:
                info["max_abs_diff_px"] = export.torchscript_max_difference(tmp, model, h, w)
        if not args.no_check:  # one refusal for both formats: a file off by more than --tolerance is not written
            worst = max(info["max_abs_diff_px"].values())
            if not worst <= args.tolerance:
                runtime = "onnxruntime" if args.format == "onnx" else "TorchScript"
                raise RsadaptError(f"{args.model}: {runtime} differs from torch by {worst:.3g} px (> --tolerance "
                                   f"{args.tolerance}); not written to {args.out}")
        try:
            os.replace(tmp, args.out)
        except OSError as exc:
            raise output_error(args.out, exc, what="--out") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    info["out"] = str(args.out)
    print(json.dumps(info))
    return 0
