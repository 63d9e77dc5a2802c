"""Reproduce the seed-000 oscillator paper (Figs. 7, 9-13) with the closure of toolbox.oscillator.

``run(out_dir, tool=None)`` computes the paper's quantities at 20, 25 and 30 L/s, writes PNG
figures into ``out_dir`` (if given) and returns a JSON-ready report with the paper's claims, each
with ``holds`` and the measured figures. ``format_report(report)`` renders it for a terminal.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from toolbox.impulse_response import StringSegment, seed000_segment, train_response
from toolbox.oscillator import LPS, OscillatorCycle, oscillator_summary, seed000, valve_body_motion

FLOWS_LPS = (20.0, 25.0, 30.0)
SWEEP_LPS = tuple(np.linspace(15.0, 35.0, 41))


def _exponent(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(np.log(x), np.log(np.abs(y)), 1)[0])


def _strictly_increasing(v) -> bool:
    return bool(np.all(np.diff(np.asarray(v, dtype=float)) > 0))


def run(out_dir: pathlib.Path | None, tool: Any = None, segment: StringSegment | None = None) -> dict:
    """Compute the paper's quantities; write figures to ``out_dir`` if not None.

    Parameters
    ----------
    out_dir : directory for PNG figures (created), or None for no figures.
    tool : OscillatorGeometry (default ``seed000()``) or DataSheetOscillator covering 15-35 L/s
        (valve-body kinematics need the geometric tool and are skipped otherwise).
    segment : string segment for Figs. 12-13 (default ``seed000_segment()``, undamped, Eq. 40).

    Returns
    -------
    dict with ``flows_lps``, ``per_flow`` (list of dicts, SI), ``summaries``, ``exponents``,
    ``claims`` (list of {id, claim, holds, measured, note}) and ``figures`` (paths).
    """
    tool = seed000() if tool is None else tool
    segment = seed000_segment() if segment is None else segment
    geometric = isinstance(tool.cycle(FLOWS_LPS[0] * LPS), OscillatorCycle)
    flows = np.array(FLOWS_LPS)
    cycles = [tool.cycle(q * LPS) for q in flows]

    per_flow, curves = [], []
    for q, c in zip(flows, cycles):
        t = np.linspace(0.0, c.period, 40001)
        string = train_response(segment, c, t)
        row = {
            "flow_lps": float(q), "period_s": c.period, "frequency_hz": c.frequency,
            "impulses_Nms": [float(h) for h in c.impulses],
            "contact_durations_s": [float(w) for w in c.contact_durations],
            "peak_torque_Nm": c.peak_torque, "mean_abs_torque_Nm": c.mean_abs_torque,
            "contact_mean_torque_Nm": float(abs(c.impulses[0]) / c.contact_durations[0]),
            "pressure_drop_Pa": c.pressure_drop,
            "string_max_angle_rad": float(np.abs(string.angle).max()),
            "string_max_speed_rad_s": float(np.abs(string.angular_velocity).max()),
        }
        curve = {"t": t, "string": string}
        if geometric:
            # a little past the period so that the fourth impact (at t = period) is visible
            motion = valve_body_motion(c, np.linspace(0.0, 1.03 * c.period, 40001))
            row.update({
                "hammer_stroke_time_s": c.hammer_stroke_time, "fork_stroke_time_s": c.fork_stroke_time,
                "hammer_pressure_Pa": c.hammer_pressure, "fork_pressure_Pa": c.fork_pressure,
                "hammer_speed_at_impact_rad_s": c.hammer_speed_at_impact,
                "fork_relative_speed_at_impact_rad_s": c.fork_relative_speed_at_impact,
                "elastic_contact_durations_s": [float(w) for w in c.elastic_contact_durations],
                "valve_peak_speed_rad_s": float(motion.angular_velocity.max()),
                "valve_angle_per_cycle_rad": float(np.interp(c.period + c.contact_durations[-1], motion.time, motion.angle)),
            })
            curve["valve"] = motion
        per_flow.append(row)
        curves.append(curve)

    sweep = np.array([q for q in SWEEP_LPS])
    sweep_cycles = [tool.cycle(q * LPS) for q in sweep]
    col = lambda key: np.array([r[key] for r in per_flow])  # noqa: E731
    exps = {
        "period": _exponent(flows, col("period_s")),
        "impulse_H1": _exponent(flows, [r["impulses_Nms"][0] for r in per_flow]),
        "mean_abs_torque": _exponent(flows, col("mean_abs_torque_Nm")),
        "contact_mean_torque": _exponent(flows, col("contact_mean_torque_Nm")),
        "peak_torque": _exponent(flows, col("peak_torque_Nm")),
        "pressure_drop": _exponent(flows, col("pressure_drop_Pa")),
    }
    if geometric:
        exps["valve_peak_speed"] = _exponent(flows, col("valve_peak_speed_rad_s"))
        exps["valve_angle_per_cycle"] = _exponent(flows, col("valve_angle_per_cycle_rad"))
        exps["hammer_pressure"] = _exponent(flows, col("hammer_pressure_Pa"))

    def claim(cid, text, holds, measured, note=""):
        return {"id": cid, "claim": text, "holds": bool(holds), "measured": measured, "note": note}

    periods = col("period_s")
    claims = [
        claim("period_decreases", "collision period decreases as the inlet flow increases",
              np.all(np.diff(periods) < 0), {"period_s": periods.tolist()}),
        claim("period_inverse_flow", "collision period is inversely proportional to the inlet flow",
              abs(exps["period"] + 1.0) < 0.02, {"exponent": exps["period"]}),
        claim("torque_increases", "average torque increases with the inlet flow",
              _strictly_increasing(col("mean_abs_torque_Nm")) and _strictly_increasing(col("contact_mean_torque_Nm")),
              {"mean_abs_torque_Nm": col("mean_abs_torque_Nm").tolist(),
               "contact_mean_torque_Nm": col("contact_mean_torque_Nm").tolist()}),
        claim("torque_proportional", "average torque is proportional to the inlet flow",
              abs(exps["contact_mean_torque"] - 1.0) < 0.05,
              {"contact_mean_torque_exponent": exps["contact_mean_torque"],
               "cycle_mean_abs_torque_exponent": exps["mean_abs_torque"]},
              "paper's average torque H/(2 t0) over a contact: exponent 1 for the linear law, 6/5 for "
              "Hertz; the cycle-mean |torque| grows as q^2"),
        claim("peak_torque_increases", "impact torque increases with the inlet flow",
              _strictly_increasing(col("peak_torque_Nm")), {"peak_torque_Nm": col("peak_torque_Nm").tolist()}),
        claim("constant_pressure", "the trends hold at constant inlet pressure (abstract)",
              abs(exps["pressure_drop"]) < 0.05, {"pressure_drop_exponent": exps["pressure_drop"],
                                                  "pressure_drop_Pa": col("pressure_drop_Pa").tolist()},
              "period ~ 1/q needs drive pressure ~ q^2"),
        claim("string_angle_increases", "string vibration angle increases with the inlet flow (Fig. 12)",
              _strictly_increasing(col("string_max_angle_rad")),
              {"string_max_angle_rad": col("string_max_angle_rad").tolist()},
              "undamped segment: H2 adds to or cancels H1's ringing depending on w_n t2; the first "
              "impact's amplitude alone is exactly ~ q"),
        claim("string_angle_magnitude", "string vibration angle is about 4e-4 rad at most (read '4x10^4' as 4e-4)",
              2e-4 <= col("string_max_angle_rad").max() <= 8e-4,
              {"max_angle_rad": float(col("string_max_angle_rad").max())},
              "depends on the assumed segment (paper gives no J_d, K_d)"),
        claim("string_speed_increases", "string vibration angular velocity increases with the inlet flow (Fig. 13)",
              _strictly_increasing(col("string_max_speed_rad_s")),
              {"string_max_speed_rad_s": col("string_max_speed_rad_s").tolist()}),
    ]
    if geometric:
        claims += [
            claim("valve_speed_increases", "valve-body angular velocity increases with the inlet flow (Fig. 10)",
                  _strictly_increasing(col("valve_peak_speed_rad_s")),
                  {"valve_peak_speed_rad_s": col("valve_peak_speed_rad_s").tolist(),
                   "exponent": exps["valve_peak_speed"]}),
            claim("valve_angle_proportional", "valve-body angular displacement is proportional to the inlet flow (Fig. 11)",
                  abs(exps["valve_angle_per_cycle"] - 1.0) < 0.05,
                  {"valve_angle_per_cycle_rad": col("valve_angle_per_cycle_rad").tolist(),
                   "exponent": exps["valve_angle_per_cycle"]},
                  "speeds ~ q but times ~ 1/q: the angle swept per cycle does not depend on flow"),
        ]

    report = {
        "flows_lps": flows.tolist(),
        "tool": type(tool).__name__,
        "segment": {"inertia_kg_m2": segment.inertia, "stiffness_Nm_per_rad": segment.stiffness,
                    "damping_Nms_per_rad": segment.damping,
                    "natural_frequency_hz": segment.natural_frequency / (2 * np.pi)},
        "per_flow": per_flow,
        "summaries": {f"{q:g}": oscillator_summary(tool, float(q)) for q in flows},
        "exponents": exps,
        "claims": claims,
        "figures": [],
    }
    if out_dir is not None:
        report["figures"] = _figures(pathlib.Path(out_dir), flows, cycles, curves, sweep, sweep_cycles, geometric)
    return report


def _figures(out: pathlib.Path, flows, cycles, curves, sweep, sweep_cycles, geometric) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(str(p))

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(sweep, [c.period * 1e3 for c in sweep_cycles], "-", label="closure")
    ax.plot(flows, [c.period * 1e3 for c in cycles], "o")
    ax.set(xlabel="inlet flow [L/s]", ylabel="collision period [ms]", title="Period vs flow (cf. Fig. 7)")
    ax.grid(True)
    save(fig, "fig07_period_vs_flow.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(sweep, [abs(c.impulses[0]) / c.contact_durations[0] for c in sweep_cycles], "-",
            label="mean over the hammer contact, |H1|/width")
    ax.plot(sweep, [c.peak_torque for c in sweep_cycles], "--", label="peak (half-sine)")
    ax.plot(sweep, [c.mean_abs_torque * 100 for c in sweep_cycles], ":", label="cycle mean |T| x 100")
    ax.set(xlabel="inlet flow [L/s]", ylabel="torque [N m]", title="Impact torque vs flow (cf. Figs. 8-9)")
    ax.legend()
    ax.grid(True)
    save(fig, "fig09_torque_vs_flow.png")

    if geometric:
        for name, key, label in (("fig10_valve_speed.png", "angular_velocity", "valve-body speed [rad/s]"),
                                 ("fig11_valve_angle.png", "angle", "valve-body angle [rad]")):
            fig, ax = plt.subplots(figsize=(6, 4))
            for q, cv in zip(flows, curves):
                ax.plot(cv["valve"].time * 1e3, getattr(cv["valve"], key), label=f"{q:g} L/s")
            ax.set(xlabel="time in cycle [ms]", ylabel=label, title="Free valve body over one cycle")
            ax.legend()
            ax.grid(True)
            save(fig, name)

    for name, key, label in (("fig12_string_angle.png", "angle", "vibration angle [rad]"),
                             ("fig13_string_speed.png", "angular_velocity", "vibration speed [rad/s]")):
        # one y-scale for every flow, so the trend with the flow reads at a glance
        fig, axes = plt.subplots(len(flows), 1, figsize=(7, 7.5), sharex=True, sharey=True)
        for ax, q, cv in zip(axes, flows, curves):
            y = getattr(cv["string"], key)
            ax.plot(cv["t"] * 1e3, y, lw=0.6)
            peak = float(np.abs(y).max())
            ax.axhline(peak, color="C3", lw=0.8, ls="--")
            ax.axhline(-peak, color="C3", lw=0.8, ls="--")
            unit = label[label.index("[") + 1:label.index("]")]
            ax.set(ylabel=label, title=f"q1 = {q:g} L/s: max |{key.replace('_', ' ')}| {peak:.3g} {unit}")
            ax.grid(True)
        axes[-1].set_xlabel("time in one oscillator cycle [ms]")
        fig.suptitle(f"{'Fig. 12' if key == 'angle' else 'Fig. 13'}: string response to the impacts "
                     "(same scale for every flow; dashed: the peak)", fontsize=10)
        save(fig, name)
    return paths


def format_report(report: dict) -> str:
    """Terminal table of the per-flow figures and the claims."""
    lines = [f"Seed 000 torsional oscillator ({report['tool']}), segment "
             f"{report['segment']['natural_frequency_hz']:.1f} Hz"]
    hdr = f"{'flow':>6} {'period':>8} {'H1':>7} {'H2':>7} {'width1':>7} {'peak':>7} {'mean|T|':>8} {'dp':>8} {'string':>9}"
    unit = f"{'L/s':>6} {'ms':>8} {'N m s':>7} {'N m s':>7} {'ms':>7} {'N m':>7} {'N m':>8} {'kPa':>8} {'rad':>9}"
    lines += [hdr, unit]
    for r in report["per_flow"]:
        h = r["impulses_Nms"]
        lines.append(f"{r['flow_lps']:6.1f} {r['period_s'] * 1e3:8.2f} {h[0]:7.4f} {h[1] if len(h) > 1 else float('nan'):7.4f} "
                     f"{r['contact_durations_s'][0] * 1e3:7.4f} {r['peak_torque_Nm']:7.1f} {r['mean_abs_torque_Nm']:8.3f} "
                     f"{r['pressure_drop_Pa'] / 1e3:8.2f} {r['string_max_angle_rad']:9.2e}")
    lines.append("")
    lines.append("Claims:")
    for c in report["claims"]:
        lines.append(f"  [{'holds' if c['holds'] else 'FAILS'}] {c['claim']}")
        meas = ", ".join(f"{k}={_fmt(v)}" for k, v in c["measured"].items())
        lines.append(f"          {meas}")
        if c["note"]:
            lines.append(f"          note: {c['note']}")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
