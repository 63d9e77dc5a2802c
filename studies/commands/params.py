"""`stickslip params`: every parameter with value, unit and source."""

from __future__ import annotations

from .common import add_plant_options, plant_parameters, print_json


def register(sub) -> None:
    p = sub.add_parser("params", help="list every parameter: name, value, unit, source")
    add_plant_options(p, operating=False)
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.set_defaults(func=run)


def run(args) -> int:
    params = plant_parameters(args)
    rows = params.info()
    if args.json:
        print_json([{"name": r.name, "value": r.value, "unit": r.unit, "source": r.source,
                     "description": r.description, "group": r.group} for r in rows])
        return 0
    width = max(len(r.name) for r in rows)
    for r in rows:
        print(f"{r.name:<{width}}  {r.value:>12.6g}  {r.unit:<10}  {r.description} [{r.source}]")
    return 0
