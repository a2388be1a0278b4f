"""``rsadapt synth``: write generated satellite stereo pairs in the US3D layout."""
from __future__ import annotations


def register(sub) -> None:
    from ..data.synth.presets import REGIONS, SENSORS

    p = sub.add_parser("synth", help="generate a synthetic satellite stereo dataset (US3D layout)")
    p.add_argument("--region", default="us-suburban", help=f"{', '.join(REGIONS)} or mixed")
    p.add_argument("--sensor", default=None, help=f"{', '.join(SENSORS)} (default: the region's)")
    p.add_argument("--n", type=int, default=100, help="number of pairs")
    p.add_argument("--size", type=int, default=512, help="tile size in pixels")
    p.add_argument("--seed", type=int, default=0, help="pair i uses seed + i")
    p.add_argument("--out", required=True, help="output folder (read back with us3d:OUT)")
    p.add_argument("--gain", type=float, default=0.0, help="max relative gain change of the right view")
    p.add_argument("--gamma", type=float, default=0.0, help="max |log2 gamma| change of the right view")
    p.add_argument("--season", action="store_true", help="dry vegetation in the right view")
    p.add_argument("--cars", type=float, default=0.0, help="cars move up to this many metres between views")
    p.add_argument("--no-msi", action="store_true", help="skip the _MSI files of multispectral sensors")
    p.add_argument("--quiet", action="store_true", help="no progress bar (shown when stderr is a terminal)")
    p.set_defaults(func=run)


def run(args) -> int:
    import time

    from ..errors import RsadaptError
    from ..data.synth.export import write_us3d
    from ..data.synth.generator import Realism
    from ..data.synth.presets import resolve_preset

    region, sensor = resolve_preset(args.region + (f"+{args.sensor}" if args.sensor else ""))
    if args.n < 1 or args.size < 32:
        raise RsadaptError(f"synth: --n must be ≥ 1 and --size ≥ 32 (got {args.n}, {args.size})")
    from pathlib import Path

    from ..utils import ensure_folder

    ensure_folder(Path(args.out), "--out")  # a file or an unwritable place fails before any generation
    from tqdm.auto import tqdm

    from .common import show_progress

    start = time.perf_counter()
    with tqdm(total=args.n, desc="synth", unit="pair", disable=not show_progress(args.quiet)) as bar:
        write_us3d(args.out, region=region, sensor=sensor, n=args.n, size=args.size, seed=args.seed,
                   realism=Realism(args.gain, args.gamma, args.season, args.cars), msi=not args.no_msi,
                   progress=lambda done, total: bar.update(done - bar.n))
    elapsed = time.perf_counter() - start
    print(f"wrote {args.n} pairs ({args.size}x{args.size}, {region}"
          f"{'+' + sensor if sensor else ''}) to {args.out} in {elapsed:.1f} s; open with us3d:{args.out}")
    return 0
