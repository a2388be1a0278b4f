"""``rsadapt models [PATTERN]``: registered architectures and their capabilities (nothing is built)."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("models", help="list registered architectures and their capabilities")
    p.add_argument("pattern", nargs="?", default="*", help="fnmatch pattern, e.g. 'cfnet*'")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..plugins import get_host

    host = get_host()
    rows = []
    for name in host.models.names(args.pattern):
        e = host.models.get(name)
        rows.append({"name": name, "plugin": e.plugin, "family": e.family, "description": e.description,
                     **e.capabilities.to_dict()})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'name':<20} {'plugin':<10} {'signed':<6} {'div':>4} {'bands':<8} {'default range':<14} description")
    for r in rows:
        bands = "any" if r["band_counts"] is None else ",".join(map(str, r["band_counts"]))
        rng = f"[{r['default_range'][0]}, {r['default_range'][1]})"
        print(f"{r['name']:<20} {r['plugin']:<10} {'yes' if r['signed_range'] else 'no':<6} {r['divisor']:>4} "
              f"{bands:<8} {rng:<14} {r['description']}")
    return 0
