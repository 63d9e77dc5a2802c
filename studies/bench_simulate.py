"""Benchmark: wall time of 100 s of simulated time, against scipy at matched accuracy.

Everything is measured side by side in one run (the machine is shared and noisy, so
ratios are the figures to trust).  For each case:

1. a tight reference: cvodes at rtol 1e-10, atol 1e-13;
2. the stickslip simulator at its defaults (cvodes, rtol 1e-7), with and without JIT;
3. scipy ``solve_ivp`` (LSODA, Radau) driving the *same* CasADi right-hand side and its
   exact Jacobian, at a ladder of tolerances.  The scipy figure used in the ratio is the
   fastest run whose max bit-speed error against the reference is no larger than the
   stickslip run's (marked ``matched``); if none reaches it, the most accurate run is used
   and the ratio is marked ``unmatched`` (scipy could not reach that accuracy in the ladder).

Scipy on the stiff coupled model is slow (tens of seconds per 20 s), so the coupled cases
compare over ``scipy_horizon`` seconds (default 10 s) for all solvers, and the stickslip
time for the full 100 s is reported beside it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from toolbox.model import ModelConfig, build_model
from toolbox.parameters import seed001
from toolbox.simulation import Simulator

__all__ = ["BENCH_CASES", "run", "format_report"]


@dataclass(frozen=True)
class BenchCase:
    name: str
    coupling: str
    wob: float
    surface_speed: float
    target_s: float | None


BENCH_CASES = (
    BenchCase("torsional (220 kN @ 12.57 rad/s)", "none", 220e3, 12.57, 0.015),
    BenchCase("one-way, case 2 (220 kN @ 12.57 rad/s)", "one-way", 220e3, 12.57, None),
    BenchCase("two-way, case 3 (220 kN @ 12.57 rad/s)", "two-way", 220e3, 12.57, 1.0),
)

SCIPY_LADDER = {"LSODA": (1e-6, 1e-8, 1e-10), "Radau": (1e-6, 1e-8)}


def _timed_run(sim: Simulator, params, duration: float, repeats: int):
    """Best wall time of ``repeats`` runs, after one untimed warm-up (builds any tail integrator)."""
    sim.run(params, min(duration, sim.dt * 2))
    if duration % (sim.dt * sim.steps_per_chunk) > 1e-9:
        sim.run(params, duration)
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = sim.run(params, duration)
        best = min(best, time.perf_counter() - start)
    return best, result


def _scipy_run(model, params, duration: float, dt: float, method: str, rtol: float):
    from scipy.integrate import solve_ivp
    f = model.ode_function()
    jac = model.jacobian_functions()
    p = model.parameter_vector(params)
    u = model.default_input(params.as_dict())

    def rhs(_t, x):
        return np.asarray(f(x, u, p)).ravel()

    def jacobian(_t, x):
        return np.asarray(jac(x, u, p)[0])

    t_eval = dt * np.arange(int(round(duration / dt)) + 1)
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), model.rest_state(), method=method, t_eval=t_eval, rtol=rtol,
                    atol=rtol * 1e-3, jac=jacobian)
    wall = time.perf_counter() - start
    if not sol.success:
        return wall, None
    return wall, sol.y[model.state_index("bit_speed")]


def _variants(coupling: str) -> dict:
    """Simulator settings to compare for a model: name -> Simulator keyword arguments."""
    variants = {"cvodes": {}, "cvodes+jit": {"jit": True}}
    if coupling == "none":  # non-stiff: coarser output grid and the fixed-step scheme are fair game
        variants["cvodes dt=1e-2"] = {"dt": 1e-2}
        variants["rk4+jit dt=1e-2x10"] = {"solver": "rk4", "jit": True, "dt": 1e-2, "substeps": 10}
    return variants


def _error(result, reference) -> float:
    """Max |bit speed - reference| on the result's grid [rad/s]."""
    stride = int(round(result.dt / reference.dt))
    ref = reference["bit_speed"][::stride][:len(result.time)]
    return float(np.max(np.abs(result["bit_speed"] - ref)))


def run(duration: float = 100.0, scipy_horizon: float = 10.0, repeats: int = 3, scipy: bool = True,
        cases=BENCH_CASES, progress: bool = False) -> dict:
    """Run the benchmark; returns a JSON-ready report (times in s, errors in rad/s).

    The headline stickslip figure of a case is its fastest variant; scipy is matched to
    that variant's error over the comparison horizon.  ``progress`` shows a bar over the
    cases on standard error.
    """
    import sys

    from tqdm import tqdm
    report = {"duration_s": duration, "scipy_horizon_s": scipy_horizon, "cases": []}
    for case in tqdm(cases, desc="bench simulate", unit="case", file=sys.stderr, disable=not progress,
                     dynamic_ncols=True, leave=False):
        params = seed001().replace(wob=case.wob, surface_speed=case.surface_speed)
        model = build_model(ModelConfig(coupling=case.coupling))
        horizon = duration if case.coupling == "none" else min(scipy_horizon, duration)
        reference = Simulator(model, rtol=1e-10, atol=1e-13).run(params, duration)
        entry = {"case": case.name, "coupling": case.coupling, "target_s": case.target_s,
                 "reference": {"solver": "cvodes", "rtol": 1e-10, "atol": 1e-13,
                               "wall_s": reference.stats["wall_time_s"]}, "stickslip": []}
        for label, kwargs in _variants(case.coupling).items():
            start = time.perf_counter()
            sim = Simulator(model, **kwargs)
            build = time.perf_counter() - start
            wall, res = _timed_run(sim, params, duration, repeats)
            wall_h, res_h = (wall, res) if horizon == duration else _timed_run(sim, params, horizon, repeats)
            entry["stickslip"].append({"variant": label, "build_s": build, "wall_s": wall,
                                       "integrator_s": res.stats["wall_time_s"],
                                       "max_bit_speed_error": _error(res, reference),
                                       "wall_horizon_s": wall_h,
                                       "max_bit_speed_error_horizon": _error(res_h, reference)})
        ours = min(entry["stickslip"], key=lambda r: r["wall_s"])
        entry["headline"] = ours["variant"]
        # the targets are for 100 s of simulated time
        entry["target_met"] = None if case.target_s is None or duration != 100.0 else bool(ours["wall_s"] <= case.target_s)
        if scipy:
            runs = []
            for method, ladder in SCIPY_LADDER.items():
                for rtol in ladder:
                    wall, bit = _scipy_run(model, params, horizon, reference.dt, method, rtol)
                    err = None if bit is None else float(np.max(np.abs(bit - reference["bit_speed"][:len(bit)])))
                    runs.append({"method": method, "rtol": rtol, "wall_s": wall, "max_bit_speed_error": err})
            entry["scipy"] = runs
            ok = [r for r in runs if r["max_bit_speed_error"] is not None
                  and r["max_bit_speed_error"] <= ours["max_bit_speed_error_horizon"]]
            if ok:
                best, matched = min(ok, key=lambda r: r["wall_s"]), True
            else:
                valid = [r for r in runs if r["max_bit_speed_error"] is not None]
                best = min(valid, key=lambda r: r["max_bit_speed_error"]) if valid else None
                matched = False
            if best is not None:
                entry["speedup_vs_scipy"] = {"ratio": best["wall_s"] / ours["wall_horizon_s"], "matched": matched,
                                             "stickslip_variant": ours["variant"],
                                             "scipy_method": best["method"], "scipy_rtol": best["rtol"],
                                             "horizon_s": horizon}
        report["cases"].append(entry)
    return report


def format_report(report: dict) -> str:
    lines = [f"stickslip bench simulate: {report['duration_s']:g} s simulated per case "
             f"(scipy over {report['scipy_horizon_s']:g} s for the coupled cases); best of repeats; "
             f"errors = max |bit speed - tight cvodes reference|"]
    for e in report["cases"]:
        lines.append("")
        target = "" if e["target_s"] is None or e["target_met"] is None else \
            f"  (target <= {e['target_s']:g} s: {'met' if e['target_met'] else 'NOT met'} by {e['headline']})"
        lines.append(f"{e['case']}{target}")
        for r in e["stickslip"]:
            lines.append(f"  stickslip {r['variant']:<20} {r['wall_s']:8.3f} s wall ({r['integrator_s']:.3f} s "
                         f"integrator, {r['build_s']:.2f} s build)  error {r['max_bit_speed_error']:.1e} rad/s")
        for r in e.get("scipy", []):
            err = "failed" if r["max_bit_speed_error"] is None else f"{r['max_bit_speed_error']:.1e} rad/s"
            horizon = e.get("speedup_vs_scipy", {}).get("horizon_s", report["duration_s"])
            lines.append(f"  scipy {r['method']:<6} rtol {r['rtol']:.0e}  over {horizon:g} s"
                         f" {r['wall_s']:8.3f} s  error {err}")
        s = e.get("speedup_vs_scipy")
        if s:
            tag = "at matched accuracy" if s["matched"] else "UNMATCHED: scipy never reached stickslip's accuracy"
            lines.append(f"  speed-up of {s['stickslip_variant']} vs scipy {s['scipy_method']} rtol {s['scipy_rtol']:.0e}"
                         f" over {s['horizon_s']:g} s: {s['ratio']:.1f}x ({tag}; target >= 10x)")
    return "\n".join(lines)
