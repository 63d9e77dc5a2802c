"""Options shared by several commands: preset, operating point, ``--set`` overrides, output."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from toolbox.parameters import ParameterError, PlantParameters, get_preset
from toolbox.serialization import jsonable


def add_plant_options(parser: argparse.ArgumentParser, *, operating: bool = True) -> None:
    """--preset, --set (and --wob, --speed/--rpm, --coupling when ``operating``)."""
    parser.add_argument("--preset", default="seed001", help="parameter preset (default: seed001)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                        help="override a parameter by its name in `stickslip params` (SI units); repeatable")
    if operating:
        parser.add_argument("--wob", type=finite_float, help="weight on bit [N] (default: preset's, 220 kN)")
        speed = parser.add_mutually_exclusive_group()
        speed.add_argument("--speed", type=finite_float, metavar="RAD_PER_S", help="top-drive speed [rad/s]")
        speed.add_argument("--rpm", type=finite_float, metavar="RPM", help="top-drive speed [rev/min]")
        parser.add_argument("--coupling", choices=("none", "one-way", "two-way"), default="two-way",
                            help="lateral-torsional coupling (default: two-way)")


def finite_float(text: str) -> float:
    """argparse type: a finite float, with a one-line error otherwise."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"'{text}' is not finite")
    return value


def parse_overrides(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        if "=" not in item:
            raise ParameterError(f"--set {item!r}: expected NAME=VALUE")
        name, text = item.split("=", 1)
        name = name.strip()
        try:
            value = float(text)
        except ValueError:
            raise ParameterError(f"--set {name}={text}: '{text}' is not a number") from None
        if not math.isfinite(value):
            raise ParameterError(f"--set {name}={text}: value must be finite")
        out[name] = value
    return out


def plant_parameters(args: argparse.Namespace) -> PlantParameters:
    """Preset, then ``--set``, then the operating-point flags; validated on construction."""
    params = get_preset(args.preset)
    changes = parse_overrides(getattr(args, "overrides", []))
    if getattr(args, "wob", None) is not None:
        changes["wob"] = args.wob
    if getattr(args, "speed", None) is not None:
        changes["surface_speed"] = args.speed
    if getattr(args, "rpm", None) is not None:
        changes["surface_speed"] = args.rpm * 2.0 * math.pi / 60.0
    return params.replace(**changes) if changes else params


def print_json(obj: Any) -> None:
    json.dump(jsonable(obj), sys.stdout, indent=2, sort_keys=False, allow_nan=False)
    sys.stdout.write("\n")
