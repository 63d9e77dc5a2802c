"""`stickslip oscillator`: per-cycle characteristics of the hydraulic torsional oscillator (seed 000)."""

from __future__ import annotations

from .common import check_flow_lps, finite_float, print_json

PRESETS = ("seed000",)


def register(sub) -> None:
    p = sub.add_parser("oscillator", help="per-cycle characteristics of the torsional oscillator at a flow")
    p.add_argument("--preset", default="seed000", help="oscillator preset (default: seed000)")
    p.add_argument("--flow", type=finite_float, required=True, metavar="L_PER_S", help="inlet flow [L/s]")
    p.add_argument("--scale", type=finite_float, default=1.0, metavar="X",
                   help="impulse scale of a bigger tool of the same design (1)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def make_tool(preset: str, scale: float = 1.0):
    """The oscillator of ``preset``, its impulses scaled by ``scale``."""
    if preset not in PRESETS:
        raise ValueError(f"unknown oscillator preset '{preset}' (known: {', '.join(PRESETS)})")
    if not scale > 0:
        raise ValueError(f"--scale {scale:g}: must be > 0")
    from toolbox.oscillator import seed000
    tool = seed000()
    if scale != 1.0:
        from toolbox.averaged import ScaledTool
        tool = ScaledTool(tool, float(scale))
    return tool


def run(args) -> int:
    from toolbox.oscillator import oscillator_summary
    if not args.flow > 0:
        raise ValueError(f"--flow {args.flow:g} L/s: must be > 0")
    check_flow_lps(args.flow)
    tool = make_tool(args.preset, args.scale)
    summary = oscillator_summary(tool, args.flow)
    summary = {"flow_lps": float(args.flow), **summary}
    if args.json:
        print_json(summary)
        return 0
    print(f"stickslip oscillator: {args.preset}{'' if args.scale == 1 else f' x{args.scale:g}'} at {args.flow:g} L/s")
    print(f"  period              {summary['period_s'] * 1e3:.4g} ms  ({summary['frequency_hz']:.4g} Hz)")
    print("  impulses            " + ", ".join(f"{h:+.4g}" for h in summary["impulses_Nms"]) + " N m s")
    print(f"  peak torque         {summary['peak_torque_Nm']:.4g} N m")
    print(f"  mean |torque|       {summary['mean_abs_torque_Nm']:.4g} N m")
    print(f"  contact duration    {summary['contact_duration_s'] * 1e3:.4g} ms")
    print(f"  pressure drop       {summary['pressure_drop_Pa'] / 1e3:.4g} kPa")
    return 0
