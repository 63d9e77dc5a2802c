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
from toolbox.metrics import compute_metrics
from toolbox.radau import compiler_available
from toolbox.simulation import DEFAULT_RTOL, Simulator

__all__ = ["BENCH_CASES", "ACCURACY_METRICS", "run", "accuracy", "format_report", "format_accuracy"]


@dataclass(frozen=True)
class BenchCase:
    name: str
    coupling: str
    wob: float
    surface_speed: float
    target_s: float | None
    #: The wall time of CVODES when the target was set [s], on that day's machine: the target as a
    #: speed-up over CVODES (the faster of with and without JIT) measured in the same run, which
    #: cancels the machine's speed.
    target_baseline_s: float | None = None


BENCH_CASES = (
    BenchCase("torsional (220 kN @ 12.57 rad/s)", "none", 220e3, 12.57, 0.015),
    BenchCase("one-way, case 2 (220 kN @ 12.57 rad/s)", "one-way", 220e3, 12.57, None),
    # issue 10: "two-way case 3 takes 2.5 s per 100 s, against a goal of 1 s"
    BenchCase("two-way, case 3 (220 kN @ 12.57 rad/s)", "two-way", 220e3, 12.57, 1.0, 2.5),
)

#: Case metrics compared against the reference (issue 10: within 1 % over 100 s).
ACCURACY_METRICS = ("ssi", "whirl_frequency_hz", "contact_fraction")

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
    variants = {"cvodes": {"solver": "cvodes"}, "cvodes+jit": {"solver": "cvodes", "jit": True}}
    if coupling != "none" and compiler_available():
        variants["radau"] = {"solver": "radau"}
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
        reference = Simulator(model, solver="cvodes", rtol=1e-10, atol=1e-13).run(params, duration)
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
        # Conservative: the faster of CVODES with and without JIT.
        cvodes = min((r for r in entry["stickslip"] if r["variant"] in ("cvodes", "cvodes+jit")),
                     key=lambda r: r["wall_s"], default=None)
        if case.target_baseline_s is not None and cvodes is not None:
            asked = case.target_baseline_s / case.target_s
            got = cvodes["wall_s"] / ours["wall_s"]
            entry["target_speedup"] = {"asked": asked, "measured": got, "met": bool(got >= asked),
                                       "baseline_s": case.target_baseline_s}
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
        if e.get("target_speedup"):
            t = e["target_speedup"]
            lines.append(f"  as a speed-up over the faster cvodes variant in this run: {t['measured']:.1f}x "
                         f"(the target, {t['baseline_s']:g} s -> {e['target_s']:g} s when set, asks {t['asked']:.1f}x): "
                         f"{'met' if t['met'] else 'NOT met'}")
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


def _relative(value, reference):
    """|value - reference| / |reference|; an absolute difference where the reference is 0; None if absent."""
    if value is None or reference is None:
        return None if value is None and reference is None else float("inf")
    return abs(value - reference) / abs(reference) if reference != 0 else abs(value)


def accuracy(duration: float = 100.0, horizon: float = 10.0, window_start: float = 70.0, progress: bool = False,
             solvers: tuple[tuple[str, float], ...] | None = None) -> dict:
    """Solvers against CVODES at rtol 1e-10, atol 1e-13, on the paper's five cases.

    ``solvers``: (solver, rtol) pairs; default CVODES and Radau at their default rtol (1e-7), and
    CVODES at 1e-9, the loosest tolerance at which CVODES meets the goals on all five cases (its
    time is the fair, matched-accuracy comparison).  Per case and solver: wall time of ``duration``
    s, the max bit-speed error [rad/s] over the first ``horizon`` s, and the relative error of each
    of :data:`ACCURACY_METRICS` over ``[window_start, duration]`` (the window of the paper's
    reproduction).  Returns a JSON-ready dict.
    """
    import sys

    from tqdm import tqdm

    from studies.reproduce_lateral_torsional import CASES
    if solvers is None:
        solvers = (("cvodes", DEFAULT_RTOL["cvodes"]), ("cvodes", 1e-9))
        if compiler_available():
            solvers += (("radau", DEFAULT_RTOL["radau"]),)
    window_start = min(window_start, 0.7 * duration)
    report = {"duration_s": duration, "horizon_s": horizon, "window_start_s": window_start,
              "reference": {"solver": "cvodes", "rtol": 1e-10, "atol": 1e-13}, "cases": []}
    paper_cases = [c for c in CASES if c.number is not None]
    for case in tqdm(paper_cases, desc="bench simulate: accuracy", unit="case", file=sys.stderr,
                     disable=not progress, dynamic_ncols=True, leave=False):
        params = seed001().replace(wob=case.wob, surface_speed=case.surface_speed)
        model = build_model(ModelConfig(coupling=case.coupling))
        reference = Simulator(model, solver="cvodes", rtol=1e-10, atol=1e-13).run(params, duration)
        ref_metrics = compute_metrics(reference, window_start=window_start)
        n_h = int(round(horizon / reference.dt)) + 1
        entry = {"case": case.number, "label": case.label, "reference_wall_s": reference.stats["wall_time_s"],
                 "reference_metrics": {k: getattr(ref_metrics, k) for k in ACCURACY_METRICS}, "solvers": []}
        for solver, rtol in solvers:
            sim = Simulator(model, solver=solver, rtol=rtol)
            sim.run(params, 2 * sim.dt)                      # warm-up: loads a compiled library once
            result = sim.run(params, duration)
            metrics = compute_metrics(result, window_start=window_start)
            rel = {k: _relative(getattr(metrics, k), getattr(ref_metrics, k)) for k in ACCURACY_METRICS}
            entry["solvers"].append({
                "solver": solver, "rtol": rtol, "wall_s": result.stats["wall_time_s"],
                "nsteps": result.stats.get("nsteps"),
                "max_bit_speed_error_horizon": float(np.max(np.abs(result["bit_speed"][:n_h]
                                                                   - reference["bit_speed"][:n_h]))),
                "metrics": {k: getattr(metrics, k) for k in ACCURACY_METRICS},
                "relative_error": rel,
                "bit_speed_within_1e-3": None,
            })
            row = entry["solvers"][-1]
            row["bit_speed_within_1e-3"] = bool(row["max_bit_speed_error_horizon"] <= 1e-3)
            row["metrics_within_1pct"] = bool(all(v is not None and v <= 0.01 for v in rel.values()))
        walls = {(r["solver"], r["rtol"]): r["wall_s"] for r in entry["solvers"]}
        radau_wall = walls.get(("radau", DEFAULT_RTOL["radau"]))
        if radau_wall:
            entry["cvodes_over_radau"] = walls.get(("cvodes", DEFAULT_RTOL["cvodes"]), float("nan")) / radau_wall
            if ("cvodes", 1e-9) in walls:
                entry["cvodes_1e-9_over_radau"] = walls[("cvodes", 1e-9)] / radau_wall
        report["cases"].append(entry)
    return report


def format_accuracy(report: dict) -> str:
    lines = [f"accuracy against cvodes rtol 1e-10 (the paper's five cases, {report['duration_s']:g} s each): "
             f"bit speed over the first {report['horizon_s']:g} s (goal <= 1e-3 rad/s); SSI, whirl frequency and "
             f"contact fraction over {report['window_start_s']:g}-{report['duration_s']:g} s (goal within 1 %)"]
    for e in report["cases"]:
        ref = e["reference_metrics"]
        lines.append(f"  {e['label']}: reference SSI {_fmt(ref['ssi'])}, whirl {_fmt(ref['whirl_frequency_hz'])} Hz, "
                     f"contact {_fmt(ref['contact_fraction'])} ({e['reference_wall_s']:.1f} s)")
        for r in e["solvers"]:
            rel = ", ".join(f"{k} {_pct(v)}" for k, v in r["relative_error"].items())
            verdict = "ok" if r["bit_speed_within_1e-3"] and r["metrics_within_1pct"] else "GOAL MISSED"
            lines.append(f"    {r['solver']:<7} rtol {r['rtol']:.0e} {r['wall_s']:7.2f} s  bit speed "
                         f"{r['max_bit_speed_error_horizon']:.1e} rad/s; {rel}  [{verdict}]")
        if "cvodes_over_radau" in e:
            matched = (f", {e['cvodes_1e-9_over_radau']:.1f}x faster than cvodes at rtol 1e-9"
                       if "cvodes_1e-9_over_radau" in e else "")
            lines.append(f"    radau is {e['cvodes_over_radau']:.1f}x faster than cvodes at the same rtol{matched}")
    return "\n".join(lines)


def _fmt(v) -> str:
    return "none" if v is None else f"{v:.4g}"


def _pct(v) -> str:
    return "n/a" if v is None else ("inf" if v == float("inf") else f"{100 * v:.2f} %")
