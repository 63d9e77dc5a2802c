"""Benchmark: the plant with the torsional oscillator, 100 s of the one-way case at 30 L/s.

Measured side by side in one run (the machine is shared; compare the rows with each other):

* ``no oscillator``: the foundation's one-way case (220 kN @ 12.57 rad/s, rigid bit), the floor;
* ``pulses``: the pulse-resolved plant (bit below the tool, each impact resolved) with
  :class:`toolbox.pulse_simulation.PulseSimulator` (funnel method): CVODES without and with JIT,
  and Radau IIA (compiled; PulseSimulator's default where a C compiler is found);
* ``averaged``: the averaged model (``oscillator="averaged"``, rigid bit: the slow model for
  control), without and with JIT;
* the same two on the torsional plant alone (coupling none), the setting of a torsional MPC.

Target (issue 3): the pulse-resolved run within 5 s.  JIT compile times are reported apart.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["run", "format_report", "TARGET_S"]

TARGET_S = 5.0
#: The pulse-resolved run's wall time when the 5 s target was set (issue 10: "takes 7.6 s, against
#: 5 s", on CVODES + JIT): the target as a speed-up over CVODES + JIT in the same run.
TARGET_BASELINE_S = 7.6
FLOW = 0.030
DURATION = 100.0


def _variants():
    from toolbox.pulse_simulation import PulseSimulator
    from toolbox.model import ModelConfig, build_model
    from toolbox.oscillator import seed000
    from toolbox.simulation import Simulator
    tool = seed000()

    def base(jit):
        # jit=None: the solver's default (Radau always compiles; False would run it in the VM)
        return Simulator(build_model(ModelConfig(coupling="one-way")), jit=jit or None)

    def pulses(jit, solver="cvodes"):
        m = build_model(ModelConfig(coupling="one-way", bit_dof=True, oscillator="pulses"), oscillator_tool=tool)
        return PulseSimulator(m, tool=tool, solver=solver, jit=jit)

    def pulses_radau(_jit):
        return pulses(True, "radau")

    def averaged(jit):
        m = build_model(ModelConfig(coupling="one-way", oscillator="averaged"), oscillator_tool=tool)
        return Simulator(m, jit=jit or None)

    def torsional_pulses(jit):
        # jit=None: PulseSimulator's default (Radau, compiled, where a compiler is found)
        m = build_model(ModelConfig(coupling="none", bit_dof=True, oscillator="pulses"), oscillator_tool=tool)
        return PulseSimulator(m, tool=tool, jit=jit or None)

    def torsional_averaged(jit):
        return Simulator(build_model(ModelConfig(coupling="none", oscillator="averaged"), oscillator_tool=tool),
                         jit=jit)

    return [("no oscillator (foundation, rigid bit)", base, False),
            ("pulses (funnel), CVODES", pulses, False),
            ("pulses (funnel), CVODES + JIT", pulses, True),
            ("pulses (funnel), Radau (default)", pulses_radau, True),
            ("averaged model (rigid bit)", averaged, False),
            ("averaged model (rigid bit) + JIT", averaged, True),
            ("torsional only: pulses (funnel)", torsional_pulses, False),
            ("torsional only: averaged (rigid bit, MPC model)", torsional_averaged, False)]


def run(repeats: int = 3, duration: float = DURATION, progress: bool = False) -> dict:
    """Time each variant ``repeats`` times (best kept) over ``duration`` simulated seconds; returns a
    JSON-ready report.  ``progress`` shows a bar over the variants on standard error."""
    import sys

    from tqdm import tqdm

    from toolbox.metrics import compute_metrics
    from toolbox.parameters import seed001
    params = seed001().replace(flow_rate=FLOW)
    rows = []
    for name, make, jit in tqdm(_variants(), desc="bench oscillator", unit="variant", file=sys.stderr,
                                disable=not progress, dynamic_ncols=True, leave=False):
        t0 = time.perf_counter()
        try:
            sim = make(jit)
        except Exception as err:  # e.g. no C compiler for JIT
            rows.append({"name": name, "error": str(err).splitlines()[0]})
            continue
        build = time.perf_counter() - t0
        best, result = np.inf, None
        # the one-way averaged runs take 20-60 s each: timed once (their spread is small next to that)
        n = 1 if name.startswith("averaged") else max(1, int(repeats))
        for _ in range(n):
            t = time.perf_counter()
            result = sim.run(params, duration)
            best = min(best, time.perf_counter() - t)
        m = compute_metrics(result, window_start=0.7 * duration)
        rows.append({"name": name, "jit": jit, "wall_time_s": best, "build_s": build, "repeats": n,
                     "nsteps": result.stats.get("nsteps"), "ssi": m.ssi,
                     "stick_fraction_creep": m.stick_fraction_creep, "mean_bit_speed": m.mean_bit_speed})
    pulse_times = [r["wall_time_s"] for r in rows if r["name"].startswith("pulses") and "wall_time_s" in r]
    floor = next((r["wall_time_s"] for r in rows if r["name"].startswith("no oscillator") and "wall_time_s" in r), None)
    best_pulse = min(pulse_times) if pulse_times else None
    cvodes_jit = next((r["wall_time_s"] for r in rows if r["name"] == "pulses (funnel), CVODES + JIT"
                       and "wall_time_s" in r), None)
    speedup = None
    if cvodes_jit is not None and best_pulse is not None:
        asked = TARGET_BASELINE_S / TARGET_S
        speedup = {"asked": asked, "measured": cvodes_jit / best_pulse, "met": bool(cvodes_jit / best_pulse >= asked),
                   "baseline_s": TARGET_BASELINE_S}
    return {"case": "one-way, 220 kN @ 12.57 rad/s, oscillator seed000 at 30 L/s",
            "duration_s": duration, "repeats": repeats, "target_s": TARGET_S, "rows": rows,
            "best_pulse_resolved_s": best_pulse, "no_oscillator_s": floor,
            # the target is for 100 s of simulated time; a shorter or longer run is not judged against it
            "meets_target": None if best_pulse is None or duration != DURATION else bool(best_pulse <= TARGET_S),
            "target_speedup": speedup}


def format_report(report: dict) -> str:
    lines = [f"oscillator in the plant: {report['case']}, {report['duration_s']:g} s simulated "
             f"(best of {report['repeats']})",
             f"  {'variant':<40} {'wall [s]':>9} {'build [s]':>9} {'steps':>9} {'SSI':>7}"]
    for r in report["rows"]:
        if "error" in r:
            lines.append(f"  {r['name']:<40} failed: {r['error']}")
            continue
        ssi = "-" if r["ssi"] is None else f"{r['ssi']:.3f}"
        lines.append(f"  {r['name']:<40} {r['wall_time_s']:>9.2f} {r['build_s']:>9.2f} {r['nsteps']:>9} {ssi:>7}")
    if report["best_pulse_resolved_s"] is not None and report["meets_target"] is None:
        lines.append(f"  pulse-resolved best {report['best_pulse_resolved_s']:.2f} s for {report['duration_s']:g} s "
                     f"simulated (the {report['target_s']:g} s target is for {DURATION:g} s)")
    elif report["best_pulse_resolved_s"] is not None:
        verdict = "meets" if report["meets_target"] else "MISSES"
        lines.append(f"  pulse-resolved best {report['best_pulse_resolved_s']:.2f} s: {verdict} the "
                     f"{report['target_s']:g} s target; the same case without the oscillator takes "
                     f"{report.get('no_oscillator_s') or float('nan'):.2f} s on this machine")
    t = report.get("target_speedup")
    if t:
        lines.append(f"  as a speed-up over CVODES + JIT in this run: {t['measured']:.2f}x (the target, "
                     f"{t['baseline_s']:g} s -> {report['target_s']:g} s when set, asks {t['asked']:.2f}x): "
                     f"{'met' if t['met'] else 'NOT met'}")
    return "\n".join(lines)
