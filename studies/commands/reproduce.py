"""`stickslip reproduce TARGET`: the papers' cases, with their claims checked.

Each target is a sub-command with its own options and ``--help``:
``reproduce lateral-torsional [--out DIR] [--json] [--set NAME=VALUE ...] [--duration S]`` and
``reproduce oscillator [--out DIR] [--json]``.
"""

from __future__ import annotations

from pathlib import Path

from .common import finite_float, parse_overrides, print_json

TARGETS = ("lateral-torsional", "oscillator")


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce a paper's cases and check its claims",
                       description="Reproduce a paper's cases and check its claims: lateral-torsional (seed 001, "
                                   "Figs. 2-4) or oscillator (seed 000, Figs. 7, 9-13). "
                                   "`stickslip reproduce TARGET --help` lists the target's options.")
    targets = p.add_subparsers(dest="target", metavar="TARGET", parser_class=type(p))
    targets.required = True

    lt = targets.add_parser(
        "lateral-torsional", help="seed 001's five lateral-torsional cases and the torsion-only rows (Figs. 2-4)",
        description="Simulate seed 001's five cases (one-/two-way coupling, 160/220 kN, 10.47/12.57 rad/s) and "
                    "the four torsion-only rows from rest, 100 s each (about 30 s on 2 cores), and check the "
                    "paper's claims on the metrics of the last 30 s. With --out, figures like Figs. 2-4 and "
                    "report.json are written into DIR; nothing is written without it.")
    _common(lt)
    lt.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                    help="override a plant parameter for every case (SI), e.g. eccentricity=0.0014 (the printed "
                         "value); wob and surface_speed are set by the cases")
    lt.add_argument("--duration", type=finite_float, default=100.0, metavar="S",
                    help="simulated time per case [s] (default 100)")
    lt.add_argument("--no-progress", action="store_true", help="no progress bar on standard error")
    lt.set_defaults(func=run, target="lateral-torsional")

    osc = targets.add_parser(
        "oscillator", help="seed 000's oscillator quantities at 20, 25, 30 L/s (Figs. 7, 9-13)",
        description="The seed-000 torsional oscillator's period, impulses, torques, pressure drop and string "
                    "response at 20, 25 and 30 L/s beside the paper's claims. With --out, the figures "
                    "(Figs. 7, 9-13) and report.json are written into DIR.")
    _common(osc)
    osc.set_defaults(func=run, target="oscillator", overrides=[], duration=None, no_progress=True)


def _common(p) -> None:
    p.add_argument("--out", metavar="DIR", help="write figures (and report.json) into DIR (default: none written)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args) -> int:
    out_dir = Path(args.out) if args.out else None
    if args.target == "lateral-torsional":
        from studies import reproduce_lateral_torsional as study
        overrides = parse_overrides(args.overrides)
        if overrides:  # validate names and values before the long run
            from toolbox.parameters import seed001
            seed001().replace(**overrides)
        report = study.run(out_dir=out_dir, duration=args.duration, overrides=overrides or None,
                           progress=not args.no_progress)
    else:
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
