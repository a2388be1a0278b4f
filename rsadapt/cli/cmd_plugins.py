"""``rsadapt plugins``: every plugin found through the entry-point group, with its status."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("plugins", help="list plugins (name, version, module, status, error)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..plugins import list_plugins

    infos = list_plugins()
    if args.json:
        print(json.dumps([i.to_dict() for i in infos], indent=2))
        return 0
    print(f"{'name':<16} {'version':<10} {'status':<8} module")
    for i in infos:
        print(f"{i.name:<16} {i.version:<10} {i.status:<8} {i.module}" + (f"  ({i.error})" if i.error else ""))
    return 0
