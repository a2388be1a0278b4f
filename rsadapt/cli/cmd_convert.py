"""``rsadapt convert ARCH --src CKPT --disp-range DMIN DMAX (--stats S | --normalization M) --out DIR``."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("convert", help="turn a network checkpoint into an adapted rsadapt model directory")
    p.add_argument("arch", help="registered architecture, e.g. cfnet")
    p.add_argument("--src", required=True, help="checkpoint: .ckpt/.tar/.pth (weights_only) or .safetensors")
    p.add_argument("--disp-range", nargs=2, type=int, required=True, metavar=("DMIN", "DMAX"),
                   help="signed half-open range [DMIN, DMAX) of the target data")
    p.add_argument("--stats", help="stats.json from `rsadapt stats` (dataset normalisation)")
    p.add_argument("--normalization", choices=["dataset", "image", "imagenet", "none"], default=None,
                   help="normalisation mode (default: dataset with --stats)")
    p.add_argument("--bit-depth", type=int, default=None, help="bit depth for --normalization imagenet")
    p.add_argument("--in-chans", type=int, default=3, help="input bands (a 3-band first conv is refit)")
    p.add_argument("--tag", default=None, help="zoo tag written into the card")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..convert import convert_checkpoint
    from ..errors import RsadaptError
    from ..model_name import local_dir

    if args.normalization == "dataset" and not args.stats:
        raise RsadaptError("convert: --normalization dataset needs --stats stats.json")
    out = convert_checkpoint(args.arch, args.src, args.out, disp_range=tuple(args.disp_range), stats=args.stats,
                             normalization=args.normalization, in_chans=args.in_chans, tag=args.tag,
                             bit_depth=args.bit_depth)
    print(f"wrote {out}/model.safetensors and {out}/card.json (load with create_model({local_dir(out)!r}, pretrained=True))")
    return 0
