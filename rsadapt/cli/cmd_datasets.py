"""``rsadapt datasets``: registered dataset kinds usable in spec strings."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("datasets", help="list dataset kinds (spec strings kind:location?key=value)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..plugins import get_host

    rows = [{"kind": e.kind, "plugin": e.plugin, "description": e.description} for e in get_host().datasets.entries()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'kind':<12} {'plugin':<10} description")
    for r in rows:
        print(f"{r['kind']:<12} {r['plugin']:<10} {r['description']}")
    print("\nspec: kind:location[:more]?key=value&...  common options: nodata, bands, limit, gt=0, crop=N")
    return 0
