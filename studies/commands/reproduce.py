"""`stickslip reproduce TARGET`: the papers' cases, with their claims checked."""

from __future__ import annotations

from pathlib import Path

from .common import finite_float, parse_overrides, print_json

TARGETS = ("lateral-torsional", "oscillator")


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce a paper's cases and check its claims")
    p.add_argument("target", choices=TARGETS, help="lateral-torsional (seed 001) or oscillator (seed 000)")
    p.add_argument("--out", metavar="DIR", help="write figures (and report.json) into DIR")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="override a plant parameter (lateral-torsional), e.g. eccentricity=0.0014")
    p.add_argument("--duration", type=finite_float, default=100.0, metavar="S",
                   help="simulated time per case [s] (lateral-torsional; 100)")
    p.set_defaults(func=run)


def run(args) -> int:
    out_dir = Path(args.out) if args.out else None
    if args.target == "lateral-torsional":
        from studies import reproduce_lateral_torsional as study
        overrides = parse_overrides(args.overrides)
        if overrides:  # validate names and values before the long run
            from toolbox.parameters import seed001
            seed001().replace(**overrides)
        report = study.run(out_dir=out_dir, duration=args.duration, overrides=overrides or None)
    else:
        if args.overrides:
            raise ValueError("--set applies to the lateral-torsional plant, not to the oscillator")
        from studies import reproduce_oscillator as study
        report = study.run(out_dir)
    if out_dir is not None:
        import json
        from toolbox.serialization import jsonable
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "report.json").write_text(json.dumps(jsonable(report), indent=2))
    if args.json:
        print_json(report)
    else:
        print(study.format_report(report))
        if out_dir is not None:
            print(f"figures and report.json written to {out_dir}")
    return 0
