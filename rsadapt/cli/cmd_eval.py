"""``rsadapt eval --model M --dataset SPEC [...]``: metrics per dataset, JSON / Markdown reports, saved predictions."""
from __future__ import annotations

import json
from pathlib import Path

from ..predict.geometry import check_tile_arguments
from .common import add_model_arguments


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a model on datasets (EPE, D1, bad-x, RMSE)")
    add_model_arguments(p)
    p.add_argument("--dataset", action="append", required=True, metavar="SPEC", help="dataset spec (repeatable)")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="OUT",
                   help="print the full result as JSON on stdout instead of the tables (`--json OUT` is a "
                        "deprecated spelling of --json-out OUT)")
    p.add_argument("--json-out", metavar="OUT", help="write the full result as JSON to OUT")
    p.add_argument("--md", metavar="OUT", help="write a Markdown report")
    p.add_argument("--save-pred", metavar="DIR", help="write float32 TIFF predictions and PNG panels")
    p.add_argument("--max-samples", type=int, metavar="N", help="evaluate the first N samples of each dataset")
    p.add_argument("--tile", type=int, default=None, help="tile size for images too large to run whole")
    p.add_argument("--overlap", type=int, default=None, help="tile overlap for images too large to run whole")
    p.add_argument("--tta", metavar="STEPS", help="test-time steps, comma list of valign (label-free vertical "
                                                  "re-alignment of the right view), vflip (vertical-flip averaging), "
                                                  "lrfill (left-right check + hole filling)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import RsadaptError
    from ..evaluate import evaluate, json_ready, markdown_report, open_datasets
    from ..resolver import check_device, resolve_model
    from ..metrics import format_metrics

    if args.max_samples is not None and args.max_samples < 1:
        raise RsadaptError(f"--max-samples must be >= 1, got {args.max_samples}")
    from ..utils import OutputSet, check_output, ensure_folder
    check_tile_arguments(args.tile, args.overlap)
    check_device(args.device)
    print_json = args.json == "-"
    json_out, json_flag = args.json_out, "--json-out"
    if args.json not in (None, "-"):
        from .common import deprecated_alias

        if json_out:
            raise RsadaptError(f"eval: --json {args.json} and --json-out {json_out} both name a JSON file; "
                               f"give --json-out only")
        deprecated_alias(f"eval --json {args.json}", f"--json-out {args.json}")
        json_out, json_flag = args.json, "--json"
    # unwritable reports fail now, not after the whole evaluation
    if json_out:
        check_output(json_out, what=json_flag)
    if args.md:
        check_output(args.md, inputs=(json_out,), what="--md")
    if args.save_pred:
        ensure_folder(Path(args.save_pred), "--save-pred")
    from ..tta import parse_steps

    parse_steps(args.tta)  # a bad step fails before any work
    datasets = open_datasets(args.dataset)  # a bad spec fails before the model is built
    in_chans = args.in_chans or getattr(datasets[0][1], "bands", None)
    model = resolve_model(args.model, disp_range=args.disp_range, normalization=args.normalization,
                          in_chans=in_chans, device=args.device)
    result = evaluate(model, [ds for _, ds in datasets], save_pred=args.save_pred, max_samples=args.max_samples,
                      device=args.device, tile=args.tile, overlap=args.overlap,
                      progress=False if args.quiet else None, name=args.model, tta=args.tta or ())
    result["datasets"] = dict(zip([n for n, _ in datasets], result["datasets"].values()))
    text = json.dumps(json_ready(result), indent=2) + "\n"
    if print_json:
        print(text, end="")
    else:
        for name, ds in result["datasets"].items():
            print(f"== {name}  ({ds['n_images']} images, {ds['n_pixels']} px, {ds['seconds_per_image']:.3f} s/img)")
            print(format_metrics(ds))
    with OutputSet() as outputs:  # both reports appear together, or neither
        if json_out:
            outputs.stage_bytes(json_out, text.encode(), json_flag)
        if args.md:
            outputs.stage_bytes(args.md, markdown_report(result).encode(), "--md")
        outputs.commit()
    return 0
