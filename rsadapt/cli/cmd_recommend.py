"""``rsadapt recommend --target SPEC (--zoo [TAG ...] | --candidates SPEC ...)``: choose a model or a
training set for an unlabelled target (no ground truth is read)."""
from __future__ import annotations

import math
import sys
from pathlib import Path

from ..errors import RsadaptError

PLOT_SUFFIXES = (".png", ".svg", ".pdf")


def register(sub) -> None:
    p = sub.add_parser("recommend", help="rank zoo models or candidate training sets for an unlabelled target")
    p.add_argument("--target", required=True, help="the target pairs: a dataset spec (folder:DIR, us3d:DIR, ...)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--zoo", nargs="*", metavar="TAG",
                       help="rank zoo models (all of them, or these tags) by CE, census residual and range bounds")
    which.add_argument("--candidates", nargs="+", metavar="SPEC",
                       help="rank candidate training sets by their domain distance to the target")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="OUT",
                   help="print the ranking as JSON on stdout instead of the table (`--json OUT` is a deprecated "
                        "spelling of --json-out OUT)")
    p.add_argument("--json-out", metavar="OUT", help="write the ranking as JSON to OUT")
    p.add_argument("--plot", metavar="OUT", help="write a plot (.png/.svg/.pdf): distance vs score")
    p.add_argument("--max-pairs", type=int, default=8, help="pairs read per dataset (default 8)")
    p.add_argument("--crop", type=int, default=512,
                   help="--zoo: centre crop (px) the models are scored on; 0: whole images (default 512)")
    p.add_argument("--encoder", default="auto",
                   help="fixed encoder of the domain distance: auto (timm if available, else the zoo's "
                        "hmsmnet_lite.synth features), timm, none, or a zoo tag")
    p.add_argument("--search-range", type=int, nargs=2, metavar=("DMIN", "DMAX"), default=(-64, 64),
                   help="SGBM disparity search range of the descriptors (default -64 64)")
    p.add_argument("--weights", metavar="GROUP=W,...",
                   help="--candidates: weights of the distance's groups (radiometry, gradient, spectrum, objects, "
                        "disparity, encoder; 1 each by default), e.g. disparity=2,radiometry=0")
    p.add_argument("--no-distance", action="store_true", help="--zoo: skip the training-set distance column")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def _check_out(path: str | None, flag: str, suffixes=None) -> None:
    """Refuse an output before the ranking runs: a missing folder, a folder as the file, an unknown image
    type, or a folder where no file can be created (probed with a temp file, removed at once)."""
    import os

    from ..utils import OutputError, make_temp_beside, os_reason

    if path is None:
        return
    out = Path(path)
    if not out.parent.exists():
        raise RsadaptError(f"{flag} {path}: folder {out.parent} does not exist")
    if out.is_dir():
        raise RsadaptError(f"{flag} {path} is a folder; give a file name")
    if suffixes and out.suffix.lower() not in suffixes:
        raise RsadaptError(f"{flag} {path}: unknown image type {out.suffix or '(none)'!r} "
                           f"(use {', '.join(suffixes)})")
    try:
        fd, tmp = make_temp_beside(out)
    except OSError as exc:
        raise OutputError(f"{flag} {path}: cannot write into {out.parent}: {os_reason(exc)}") from None
    os.close(fd)
    os.unlink(tmp)


def parse_weights(text: str | None) -> dict[str, float] | None:
    from ..recommend import GROUPS

    if not text:
        return None
    out = {}
    for item in text.split(","):
        key, eq, value = item.partition("=")
        key = key.strip()
        if key not in GROUPS or not eq:
            raise RsadaptError(f"--weights {text!r}: {item!r} is not GROUP=W with GROUP one of {', '.join(GROUPS)}")
        try:
            out[key] = float(value)
        except ValueError:
            raise RsadaptError(f"--weights {text!r}: weight {value!r} of {key} is not a number") from None
        if not math.isfinite(out[key]):  # float() reads nan / inf: every distance would be NaN / inf
            raise RsadaptError(f"--weights {text!r}: weight {value.strip()!r} of {key} must be a finite number ≥ 0")
        if out[key] < 0:
            raise RsadaptError(f"--weights {text!r}: weight of {key} must be ≥ 0")
    return out


def run(args) -> int:
    from ..recommend import recommend_models, recommend_training_sets
    from ..recommend.report import json_text, table, write_json, write_plot

    if args.max_pairs < 1:
        raise RsadaptError(f"--max-pairs {args.max_pairs} must be ≥ 1")
    if args.crop < 0:
        raise RsadaptError(f"--crop {args.crop} must be ≥ 0 (0: whole images)")
    dmin, dmax = args.search_range
    if dmax <= dmin:
        raise RsadaptError(f"--search-range {dmin} {dmax}: DMAX must exceed DMIN")
    weights = parse_weights(args.weights)
    print_json = args.json == "-"
    json_out, json_flag = args.json_out, "--json-out"
    if args.json not in (None, "-"):  # the same meaning of --json as every verb (see rsadapt eval)
        from .common import deprecated_alias

        if json_out:
            raise RsadaptError(f"recommend: --json {args.json} and --json-out {json_out} both name a JSON file; "
                               f"give --json-out only")
        deprecated_alias(f"recommend --json {args.json}", f"--json-out {args.json}")
        json_out, json_flag = args.json, "--json"
    _check_out(json_out, json_flag)
    _check_out(args.plot, "--plot", PLOT_SUFFIXES)
    if args.zoo is not None:
        rec = recommend_models(args.target, args.zoo, max_pairs=args.max_pairs, crop=args.crop or None,
                               encoder=args.encoder, distance=not args.no_distance,
                               search_range=(dmin, dmax), quiet=args.quiet)
    else:
        rec = recommend_training_sets(args.target, args.candidates, max_pairs=args.max_pairs, encoder=args.encoder,
                                      weights=weights, search_range=(dmin, dmax), quiet=args.quiet)
    say = (lambda m: print(m, file=sys.stderr)) if print_json else print  # stdout holds only the JSON then
    if print_json:
        print(json_text(rec), end="")
    else:
        print(f"target: {rec.target}" + (f"   encoder: {rec.encoder}" if rec.encoder else ""))
        print(table(rec))
    if json_out:
        say(f"wrote {write_json(rec, json_out)}")
    if args.plot:
        plot = write_plot(rec, args.plot)
        if plot is None:
            print("rsadapt: warning: --plot needs matplotlib (pip install matplotlib); no plot written", file=sys.stderr)
        else:
            say(f"wrote {plot}")
    return 0
