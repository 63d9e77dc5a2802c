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


def run(duration: float = 100.0, scipy_horizon: float = 10.0, repeats: int = 3, scipy: bool = True,
        cases=BENCH_CASES) -> dict:
    """Run the benchmark; returns a JSON-ready report (times in s, errors in rad/s)."""
    report = {"duration_s": duration, "scipy_horizon_s": scipy_horizon, "cases": []}
    for case in cases:
        params = seed001().replace(wob=case.wob, surface_speed=case.surface_speed)
        model = build_model(ModelConfig(coupling=case.coupling))
        horizon = duration if case.coupling == "none" else min(scipy_horizon, duration)
        reference = Simulator(model, rtol=1e-10, atol=1e-13).run(params, duration)
        ref_bit = reference["bit_speed"]
        entry = {"case": case.name, "coupling": case.coupling, "target_s": case.target_s,
                 "reference": {"rtol": 1e-10, "wall_s": reference.stats["wall_time_s"]}}
        sims = {"cvodes": Simulator(model), "cvodes+jit": Simulator(model, jit=True)}
        for label, sim in sims.items():
            wall, res = _timed_run(sim, params, duration, repeats)
            wall_h, res_h = _timed_run(sim, params, horizon, repeats)
            n_h = len(res_h.time)
            entry[label] = {"wall_s": wall, "integrator_s": res.stats["wall_time_s"],
                            "max_bit_speed_error": float(np.max(np.abs(res["bit_speed"] - ref_bit))),
                            "wall_horizon_s": wall_h,
                            "max_bit_speed_error_horizon": float(np.max(np.abs(res_h["bit_speed"] - ref_bit[:n_h])))}
        ours = entry["cvodes"]
        if scipy:
            runs = []
            for method, ladder in SCIPY_LADDER.items():
                for rtol in ladder:
                    wall, bit = _scipy_run(model, params, horizon, sims["cvodes"].dt, method, rtol)
                    err = None if bit is None else float(np.max(np.abs(bit - ref_bit[:len(bit)])))
                    runs.append({"method": method, "rtol": rtol, "wall_s": wall, "max_bit_speed_error": err})
            entry["scipy"] = runs
            ok = [r for r in runs if r["max_bit_speed_error"] is not None
                  and r["max_bit_speed_error"] <= ours["max_bit_speed_error_horizon"]]
            if ok:
                best = min(ok, key=lambda r: r["wall_s"])
                matched = True
            else:
                valid = [r for r in runs if r["max_bit_speed_error"] is not None]
                best = min(valid, key=lambda r: r["max_bit_speed_error"]) if valid else None
                matched = False
            if best is not None:
                entry["speedup_vs_scipy"] = {"ratio": best["wall_s"] / ours["wall_horizon_s"], "matched": matched,
                                             "scipy_method": best["method"], "scipy_rtol": best["rtol"],
                                             "horizon_s": horizon}
        report["cases"].append(entry)
    return report


def format_report(report: dict) -> str:
    lines = [f"stickslip bench simulate: {report['duration_s']:g} s simulated per case "
             f"(scipy over {report['scipy_horizon_s']:g} s for the coupled cases); best of repeats"]
    for e in report["cases"]:
        lines.append("")
        lines.append(f"{e['case']}")
        for label in ("cvodes", "cvodes+jit"):
            r = e[label]
            target = "" if e["target_s"] is None or label != "cvodes" else \
                f"   target <= {e['target_s']:g} s: {'met' if r['wall_s'] <= e['target_s'] else 'NOT met'}"
            lines.append(f"  stickslip {label:<11} {r['wall_s']:8.3f} s wall ({r['integrator_s']:.3f} s integrator)  "
                         f"max |bit speed error| {r['max_bit_speed_error']:.2e} rad/s{target}")
        for r in e.get("scipy", []):
            err = "failed" if r["max_bit_speed_error"] is None else f"{r['max_bit_speed_error']:.2e} rad/s"
            lines.append(f"  scipy {r['method']:<6} rtol {r['rtol']:.0e}  {r['wall_s']:8.3f} s  max |error| {err}")
        s = e.get("speedup_vs_scipy")
        if s:
            tag = "at matched accuracy" if s["matched"] else "UNMATCHED: scipy never reached stickslip's accuracy"
            lines.append(f"  speed-up vs scipy {s['scipy_method']} rtol {s['scipy_rtol']:.0e} over {s['horizon_s']:g} s: "
                         f"{s['ratio']:.1f}x ({tag}; target >= 10x)")
    return "\n".join(lines)
