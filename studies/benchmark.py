"""The benchmark: every strategy on every scenario, KPIs, a report that opens with the headline.

``stickslip benchmark [--scenarios ...] [--strategies ...] [--out DIR] [--json]``.  Without
arguments it is the quick headline run: the severe case as a rig drills it (``tag-bottom``: off
bottom, tag, WOB ramp) beside the stress test from rest at full WOB (``startup-severe``), one-way
coupled plant, for every strategy of ``studies/strategies.toml`` that this installation has --
oscillator-only (the paper's tool, and a tool with 100x its impulse) against the controller-assisted
strategies.

Each (scenario, strategy) pair is one case of the sweep engine (:mod:`studies.sweep`): run in
parallel processes, resumable, its KPIs and a decimated trace in its own JSON file.  The report:

* ``benchmark.md`` -- the headline, then one KPI table per scenario, then the failures (a strategy
  that leaves stick-slip, hits a limit or whose run fails) with the measured reason;
* ``benchmark.json`` -- everything, machine-readable;
* ``benchmark.csv`` -- one row per case;
* ``benchmark.nc`` -- the KPIs as an xarray dataset (dims ``scenario``, ``strategy``; netCDF 3,
  readable without the toolbox);
* ``traces_<scenario>.png`` -- bit and top-drive speed of every strategy; ``kpi_heatmap.png``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from toolbox.metrics import FREE_CONTACT_FRACTION, FREE_SPEED_ERROR, FREE_SSI, verdict
from toolbox.serialization import jsonable

from .scenarios import Scenario, Strategy, case_for, load_scenario, scenario_library, strategy_library
from .sweep import SweepCase, case_key, run_sweep

__all__ = ["KPI_KEYS", "FREE_SSI", "benchmark_case", "run_benchmark", "resolve_scenarios", "resolve_strategies",
           "HEADLINE_SCENARIOS"]

#: KPIs of every case (SI units; rpm/L/s only where named).  With the oscillator's pulses resolved, the
#: bit-speed KPIs are those of the slow bit speed (averaged over one oscillator cycle); ``ssi_raw`` keeps
#: the SSI of the sampled bit speed with its impact dither.
KPI_KEYS = ("ssi", "ssi_raw", "ssi_peak_to_mean", "stick_fraction", "stick_fraction_creep", "bit_speed_error", "max_bit_speed",
            "mean_bit_speed", "peak_surface_torque", "peak_motor_torque", "peak_surface_torque_run",
            "peak_motor_torque_run", "top_drive_energy_J", "pump_energy_J", "mean_flow_lps",
            "controller_time_median_ms", "controller_time_p99_ms", "controller_time_max_ms", "fallback_steps",
            "controller_errors", "startup_steps", "startup_end_s", "wall_contact_time_run_s",
            "max_radial_displacement_run", "peak_bit_speed_run", "motor_torque_limited_samples", "flow_clipped_by_rating",
            "estimator_bit_speed_rms_error", "wall_time_s", "motor_torque_rate_limited_samples",
            "circulation_energy_J", "oscillator_energy_J", "min_flow_lps", "flow_refused_samples",
            "time_to_quench_s", "backspin_time_s", "peak_surface_torque_to_make_up", "surface_rpm_swing",
            "motor_torque_chatter_Nm_per_s",
            # lateral KPIs and the verdict (issue 16; toolbox.metrics.verdict)
            "contact_fraction", "whirl_frequency_hz", "backward_whirl", "max_radial_displacement",
            "impacts_per_minute", "speed_setpoint_rpm", "free", "verdict")

#: KPIs that are not numbers: ``backward_whirl`` and ``free`` (true/false), ``verdict`` (a list of names).
NON_NUMERIC_KPIS = ("backward_whirl", "free", "verdict")

#: The default run: the severe case as a rig drills it (off bottom, tag, WOB ramp) beside the stress test from
#: rest at full WOB.
HEADLINE_SCENARIOS = ("tag-bottom", "startup-severe")

_TRACE_STEP = 0.1   # s: the decimation of the stored traces

#: The field engineer's KPIs in the report's second table per scenario, with units.
FIELD_COLUMNS = (("time_to_quench_s", "s"), ("backspin_time_s", "s"), ("peak_surface_torque_to_make_up", "-"),
                 ("surface_rpm_swing", "rpm"), ("motor_torque_chatter_Nm_per_s", "N m/s"),
                 ("motor_torque_rate_limited_samples", "-"), ("min_flow_lps", "L/s"), ("flow_refused_samples", "-"),
                 ("circulation_energy_J", "J"), ("oscillator_energy_J", "J"))


def benchmark_case(payload: tuple) -> dict:
    """Run one strategy on one scenario (``(scenario, strategy)``, or ``(scenario, strategy, draw)`` on a draw of
    the uncertain truth, :mod:`studies.draws`); KPIs over the scenario's window and a decimated trace."""
    from toolbox.metrics import closed_loop_metrics

    from .closed_loop_study import run_case, slow_view
    scenario, strategy, draw = payload if len(payload) == 3 else (*payload, None)
    case = case_for(scenario, strategy)
    record = None
    if draw is not None:
        from .draws import draw_record, with_draw
        case = with_draw(case, draw)
        record = draw_record(case)
    outcome = run_case(case)
    r = outcome.result
    window = scenario.window if scenario.window is not None else 0.3 * scenario.duration
    kpis = closed_loop_metrics(r, window_start=r.time[-1] - window, setpoint=outcome.setpoint)
    slow = slow_view(r, case)
    kpis["ssi_raw"] = kpis["ssi"]
    if slow is not None:
        # The oscillator's pulses resolved: stick-slip is judged on the slow (cycle-averaged) bit speed.
        m = closed_loop_metrics(slow, window_start=r.time[-1] - window, setpoint=outcome.setpoint)
        for key in ("ssi", "ssi_peak_to_mean", "stick_fraction", "stick_fraction_creep", "max_bit_speed",
                    "mean_bit_speed", "bit_speed_error", "time_to_quench_s", "backspin_time_s"):
            kpis[key] = m[key]
        sp = kpis["speed_setpoint_rpm"] * math.pi / 30.0
        kpis["free"], kpis["verdict"], kpis["verdict_reasons"] = verdict(kpis, sp, r.status)
    kpis["wall_time_s"] = outcome.summary["wall_time_s"]
    times = r.controller_time[np.isfinite(r.controller_time)]
    kpis["controller_time_p99_ms"] = float(np.percentile(times, 99) * 1e3) if times.size else None
    every = max(1, int(round(_TRACE_STEP / (r.time[1] - r.time[0]))))
    trace = {"time": r.time[::every], "bit_speed": r["bit_speed"][::every],
             "top_drive_speed": r["top_drive_speed"][::every], "surface_torque": r["surface_torque"][::every],
             "motor_torque": r["applied.motor_torque"][::every], "flow": r["applied.flow"][::every],
             "setpoint": r.setpoint[::every]}
    return {"status": r.status, "message": r.message, "kpis": {k: kpis.get(k) for k in KPI_KEYS},
            "verdict_reasons": kpis.get("verdict_reasons", []),
            "trace": {k: np.asarray(v, float).round(6) for k, v in trace.items()},
            "model": outcome.model_name, "controller_name": outcome.controller_name, "limits": r.meta.get("limits"),
            "design_model": outcome.summary.get("design_model"), "plant_model": outcome.summary.get("plant_model"),
            "estimator_diagnostics": outcome.summary.get("estimator_diagnostics"),
            # an NMPC's solve budget and the clock it was measured on (None for a strategy without one)
            "time_budget": {k: outcome.summary[k] for k in ("time_budget_s", "budget_clock") if k in outcome.summary}
            or None,
            **({} if record is None else {"draw": record})}


def resolve_scenarios(names: Sequence[str] | None) -> list[Scenario]:
    """Scenario names of the library or paths of scenario files (default: the headline scenario)."""
    library = scenario_library()
    if not names:
        return [library[n] for n in HEADLINE_SCENARIOS]
    if list(names) == ["all"]:
        return list(library.values())
    out = []
    for n in names:
        if n in library:
            out.append(library[n])
        elif n.endswith(".toml") or Path(n).exists():
            out.append(load_scenario(n))
        else:
            raise ValueError(f"unknown scenario '{n}' (library: {', '.join(library)}; or a .toml file)")
    return out


def resolve_strategies(names: Sequence[str] | None, file: str | None = None) -> list[Strategy]:
    from .scenarios import load_strategies
    library = load_strategies(file) if file else strategy_library()
    if not names or list(names) == ["all"]:
        return list(library.values())
    unknown = [n for n in names if n not in library]
    if unknown:
        raise ValueError(f"unknown strategy '{unknown[0]}' (available: {', '.join(library)})")
    return [library[n] for n in names]


def run_benchmark(scenarios: Sequence[Scenario], strategies: Sequence[Strategy], out_dir: str | Path, *,
                  workers: int | None = None, scheduler: str | None = None, progress: bool = True,
                  figures: bool = True, resume: bool = True) -> dict:
    """Run the matrix and write the report; returns the JSON report (over draws of the uncertain truth:
    :func:`studies.benchmark_draws.run_benchmark_draws`)."""
    out = Path(out_dir)
    cases = [SweepCase(case_key(s.name, g.name, s.as_dict(), g.as_dict()), {"scenario": s.name, "strategy": g.name},
                       (s, g)) for s in scenarios for g in strategies]
    sweep = run_sweep(cases, benchmark_case, out, workers=workers, scheduler=scheduler, progress=progress,
                      desc="benchmark", resume=resume)
    results = {(c.labels["scenario"], c.labels["strategy"]): sweep.results[c.key] for c in cases}
    report = _report(scenarios, strategies, results, sweep)
    out.mkdir(parents=True, exist_ok=True)
    (out / "benchmark.json").write_text(json.dumps(jsonable(report), indent=2, allow_nan=False))
    _write_csv(out / "benchmark.csv", scenarios, strategies, results)
    _write_dataset(out / "benchmark.nc", scenarios, strategies, results)
    (out / "benchmark.md").write_text(_markdown(report))
    if figures:
        _figures(out, scenarios, strategies, results)
    report["files"] = sorted(str(p) for p in out.glob("*") if p.is_file())
    return report


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------
def _is_oscillator_only(g: Strategy) -> bool:
    return g.controller in ("oscillator-only",)


def _verdict(res: dict) -> tuple[bool, str]:
    """(success, reason): free by the verdict (no stick-slip, no backward whirl or sustained contact, the bit at
    its set point) and completed, or why not (measured); limits and fallbacks are reported beside it."""
    if res.get("status") == "failed":
        return False, f"the run failed: {res.get('error', '')}"
    k = res["kpis"]
    reasons = []
    if res.get("status") == "partial":
        reasons.append(f"the plant's integrator failed ({res.get('message', '')[:120]})")
    reasons += [r for r in res.get("verdict_reasons", []) if not r.startswith("the run did not complete")]
    if k.get("motor_torque_limited_samples"):
        reasons.append(f"motor-torque limit reached at {k['motor_torque_limited_samples']} samples")
    if k.get("fallback_steps"):
        reasons.append(f"{k['fallback_steps']} controller steps fell back to the SoftSpeed-like PI")
    ok = bool(k.get("free")) and res.get("status") == "completed"
    return ok, "; ".join(reasons)


def _report(scenarios, strategies, results, sweep) -> dict:
    kpis = {s.name: {g.name: results[(s.name, g.name)].get("kpis") for g in strategies} for s in scenarios}
    verdicts = {s.name: {g.name: _verdict(results[(s.name, g.name)]) for g in strategies} for s in scenarios}
    headline = []
    for s in scenarios:
        osc = [g for g in strategies if _is_oscillator_only(g)]
        ctrl = [g for g in strategies if not _is_oscillator_only(g) and g.name != "open-loop"]

        def ssi(g, row=kpis[s.name]):
            return (row[g.name] or {}).get("ssi")

        # The best is the free one with the lowest SSI: a quiet torsion with the BHA rolling on the wall is not
        # best.  Only when none is free, the lowest SSI (``best_controller_free`` says which).
        ranked = [g for g in ctrl if ssi(g) is not None]
        free_ctrl = [g for g in ranked if verdicts[s.name][g.name][0]]
        best_ctrl = min(free_ctrl or ranked, key=ssi, default=None)
        headline.append({
            "scenario": s.name,
            "open_loop_ssi": next((ssi(g) for g in strategies if g.name == "open-loop"), None),
            "open_loop_free": next((verdicts[s.name][g.name][0] for g in strategies if g.name == "open-loop"), None),
            "oscillator_only": {g.name: ssi(g) for g in osc},
            "controller_assisted": {g.name: ssi(g) for g in ctrl},
            "best_controller": None if best_ctrl is None else best_ctrl.name,
            "best_controller_ssi": None if best_ctrl is None else ssi(best_ctrl),
            "best_controller_free": None if best_ctrl is None else verdicts[s.name][best_ctrl.name][0],
            "oscillator_only_free": {g.name: verdicts[s.name][g.name][0] for g in osc},
            "controller_free": {g.name: verdicts[s.name][g.name][0] for g in ctrl},
        })
    failures = [{"scenario": s.name, "strategy": g.name, "reason": verdicts[s.name][g.name][1]}
                for s in scenarios for g in strategies if not verdicts[s.name][g.name][0]]
    # The drive's and the pumps' limits, listed beside the results: one machine for every strategy.
    limits = {}
    for s in scenarios:
        seen = [results[(s.name, g.name)].get("limits") for g in strategies]
        seen = [x for x in seen if x]
        limits[s.name] = seen[0] if seen and all(x == seen[0] for x in seen) else (seen or None)
    return {"scenarios": [s.as_dict() for s in scenarios], "strategies": [g.as_dict() for g in strategies],
            "free_ssi": FREE_SSI, "free_contact_fraction": FREE_CONTACT_FRACTION, "free_speed_error": FREE_SPEED_ERROR,
            "headline": headline, "kpis": kpis, "limits": limits,
            "models": {s.name: {g.name: {k: results[(s.name, g.name)].get(k) for k in ("design_model", "plant_model")}
                                for g in strategies} for s in scenarios},
            "time_budgets": {s.name: {g.name: results[(s.name, g.name)].get("time_budget") for g in strategies}
                             for s in scenarios},
            "success": {s: {g: v[0] for g, v in row.items()} for s, row in verdicts.items()},
            "failures": failures, "ran": sweep.ran, "skipped_done": sweep.skipped, "failed_runs": sweep.failed,
            "wall_time_s": sweep.wall_time_s}


def _fmt(v, digits=3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _names(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _span(values: list[float], fmt) -> str:
    lo, hi = min(values), max(values)
    return fmt(lo) if fmt(lo) == fmt(hi) else f"{fmt(lo)}-{fmt(hi)}"


def _opening(report: dict) -> str:
    """Two or three plain sentences that answer the user's question with the run's numbers: which strategies
    are free, by how much they beat the oscillator alone, at what cost (the headline scenario; a fourth
    sentence over all scenarios when the run has several)."""
    names = [s["name"] for s in report["scenarios"]]
    main = next((n for n in HEADLINE_SCENARIOS if n in names), names[0])
    text = _scenario_opening(report, main)
    if len(names) > 1:
        n = len(names)
        count = {g["name"]: sum(bool(report["success"][s][g["name"]]) for s in names) for g in report["strategies"]}
        where = {g["name"]: [s for s in names if report["success"][s][g["name"]]] for g in report["strategies"]}
        groups = [(f"in all {n} scenarios", [g for g, c in count.items() if c == n]),
                  ("in some", [f"{g} ({_names(where[g]) + ' only' if n <= 4 else f'{c} of {n}'})"
                               for g, c in count.items() if 0 < c < n]),
                  ("in none", [g for g, c in count.items() if c == 0])]
        text += " Over all scenarios, free " + "; ".join(f"{label}: {_names(g)}" for label, g in groups if g) + "."
    return text


VERDICT_WORDS = "no stick-slip, no backward whirl or sustained contact, the bit at its set point"


def _why_not(kpis: dict | None, ssi: float | None) -> str:
    """'SSI 1.26: stick-slip' -- the SSI and the verdict's failing criteria (a run may fail with a low SSI)."""
    failing = ", ".join((kpis or {}).get("verdict") or []) or "not free"
    return f"SSI {_fmt(ssi)}: {failing}"


def _scenario_opening(report: dict, scenario: str) -> str:
    kpis, ok = report["kpis"][scenario], report["success"][scenario]
    order = [g["name"] for g in report["strategies"]]
    oscillator = {g["name"] for g in report["strategies"] if g["controller"] in ("oscillator-only",)}
    ssi = {n: (kpis[n] or {}).get("ssi") for n in order}
    free = [n for n in order if ok[n]]
    stuck = [f"{n} ({_why_not(kpis[n], ssi[n])})" for n in order if not ok[n]]
    if not free:
        best = min((n for n in order if ssi[n] is not None), key=lambda n: ssi[n], default=None)
        return (f"On {scenario} no strategy is free by the verdict ({VERDICT_WORDS} over the KPI window)"
                + ("." if best is None else f"; the lowest SSI is {_fmt(ssi[best])} ({best})."))
    text = (f"On {scenario}, {len(free)} of {len(order)} strategies are free by the verdict ({VERDICT_WORDS} "
            f"over the KPI window): {_names(free)}" + (f"; {_names(stuck)} are not." if stuck else "."))
    refs = [n for n in order if n in oscillator and ssi[n] is not None] or [n for n in order if n == "open-loop"
                                                                             and ssi[n] is not None]
    assisted = [n for n in free if n not in oscillator and ssi[n] is not None]
    if not refs or not assisted:
        return text
    ref = min(refs, key=lambda n: ssi[n])
    alone = "the oscillator alone" if ref in oscillator else "the open loop"
    by = sorted(assisted, key=lambda n: ssi[n])
    ratio = {n: ssi[ref] / max(ssi[n], 1e-12) for n in by}

    def times(x: float) -> str:   # 4700 times lower, not 4.7e+03; 16 times higher, not 0.063 times lower
        y = x if x >= 1 else 1 / x
        return (f"{float(f'{y:.2g}'):.0f}" if y >= 100 else f"{y:.2g}") + (" times lower" if x >= 1 else " times higher")
    free_too = ", free here too" if ok[ref] else ""
    text += (f" Against {alone} ({ref}, SSI {_fmt(ssi[ref])}{free_too}) their SSI is "
             + (f"{times(ratio[by[0]])} ({by[0]}, {_fmt(ssi[by[0]])})" if len(by) == 1 else
                f"{times(ratio[by[-1]])} ({by[-1]}, {_fmt(ssi[by[-1]])}) to {times(ratio[by[0]])} ({by[0]}, "
                f"{_fmt(ssi[by[0]])})") + ".")
    k = {n: kpis[n] for n in by + [ref]}
    mj, knm = (lambda v: f"{v / 1e6:.3g}"), (lambda v: f"{v / 1e3:.3g}")
    pump = [k[n].get("pump_energy_J") or 0.0 for n in by]
    slowest = max(by, key=lambda n: k[n].get("controller_time_median_ms") or 0.0)
    text += (f" They cost {_span(pump, mj)} MJ of pump energy ({ref}: {mj(k[ref].get('pump_energy_J') or 0.0)} MJ), "
             f"{_span([k[n]['top_drive_energy_J'] for n in by], mj)} MJ of top-drive energy "
             f"({mj(k[ref]['top_drive_energy_J'])} MJ), a peak surface torque over the window of "
             f"{_span([k[n]['peak_surface_torque'] for n in by], knm)} kN m ({knm(k[ref]['peak_surface_torque'])} "
             f"kN m) and at most {_fmt(k[slowest]['controller_time_median_ms'])} ms median per controller step "
             f"({slowest}).")
    return text


def _markdown(report: dict) -> str:
    lines = ["# Benchmark: oscillator-only against controller-assisted mitigation", ""]
    lines.append(_opening(report))
    lines.append("")
    lines.append(f"Free means all of: no stick-slip (SSI < {report['free_ssi']} over the KPI window; SSI = (max - min) / "
                 "(2 mean) of the bit speed, the half peak-to-peak convention; `ssi_peak_to_mean` is twice it); no "
                 f"backward whirl and no sustained contact (contact fraction < {report['free_contact_fraction']}, the "
                 f"whirl not backward); the bit within {100 * report['free_speed_error']:g} % of its set point "
                 "(docs/whirl.md).")
    lines.append("")
    lines.append("## Headline")
    lines.append("")
    for h in report["headline"]:
        osc = ", ".join(f"{n} SSI {_fmt(v)}" for n, v in h["oscillator_only"].items()) or "none run"
        ctrl = ", ".join(f"{n} SSI {_fmt(v)}" for n, v in h["controller_assisted"].items()) or "none run"
        lines.append(f"- **{h['scenario']}**: open loop SSI {_fmt(h['open_loop_ssi'])}; oscillator only: {osc}; "
                     f"controller-assisted: {ctrl}. Best: {h['best_controller']} (SSI {_fmt(h['best_controller_ssi'])}"
                     + ("" if h.get("best_controller_free") else ", the lowest SSI; none is free") + "). "
                     "Free by the verdict (no stick-slip, no backward whirl or contact, the bit at its set point): "
                     + (", ".join(n for n, ok in {"open-loop": h.get("open_loop_free"), **h["oscillator_only_free"],
                                                  **h["controller_free"]}.items() if ok)
                        or "none") + ".")
    lines.append("")
    cols = ("ssi", "ssi_peak_to_mean", "stick_fraction_creep", "bit_speed_error", "max_bit_speed",
            "contact_fraction", "whirl_frequency_hz", "max_radial_displacement", "impacts_per_minute",
            "speed_setpoint_rpm", "peak_surface_torque", "peak_motor_torque", "top_drive_energy_J", "pump_energy_J",
            "oscillator_energy_J", "controller_time_median_ms", "controller_time_max_ms", "fallback_steps")
    units = ("-", "-", "-", "-", "rad/s", "-", "Hz", "m", "1/min", "rpm", "N m", "N m", "J", "J", "J", "ms", "ms", "-")
    for s in report["scenarios"]:
        lines.append(f"## {s['name']}")
        lines.append("")
        lines.append(s["description"])
        lines.append("")
        lines.append(_limits_line(report["limits"].get(s["name"])))
        lines.append("")
        lines.append("| strategy | free | failing | " + " | ".join(f"{c} [{u}]" for c, u in zip(cols, units)) + " |")
        lines.append("|---|---|---|" + "---|" * len(cols))
        for g in report["strategies"]:
            k = report["kpis"][s["name"]][g["name"]] or {}
            free = "yes" if report["success"][s["name"]][g["name"]] else "no"
            failing = ", ".join(k.get("verdict") or []) or "-"
            lines.append(f"| {g['name']} | {free} | {failing} | " + " | ".join(_fmt(k.get(c)) for c in cols) + " |")
        lines.append("")
        lines.extend(_model_table(report.get("models", {}).get(s["name"], {})))
        lines.append("What the driller sees:")
        lines.append("")
        lines.append("| strategy | " + " | ".join(f"{c} [{u}]" for c, u in FIELD_COLUMNS) + " |")
        lines.append("|---|" + "---|" * len(FIELD_COLUMNS))
        for g in report["strategies"]:
            k = report["kpis"][s["name"]][g["name"]] or {}
            lines.append(f"| {g['name']} | " + " | ".join(_fmt(k.get(c)) for c, _ in FIELD_COLUMNS) + " |")
        lines.append("")
    lines.append("## Where a strategy fails, and why (measured)")
    lines.append("")
    if not report["failures"]:
        lines.append("Every strategy is free (no stick-slip, no backward whirl or sustained contact) on every scenario.")
    for f in report["failures"]:
        lines.append(f"- {f['scenario']} / {f['strategy']}: {f['reason']}")
    lines.append("")
    return "\n".join(lines)


def _model_table(models: dict) -> list[str]:
    """The design model of each strategy beside the plant (a short table; the JSON holds the full comparison)."""
    rows = [(g, m["design_model"], m["plant_model"]) for g, m in models.items() if m and m.get("plant_model")]
    if not rows:
        return []
    plant = rows[0][2]
    out = [f"Prediction models against the plant ({plant['configuration']}, {plant['n_states']} states; "
           "docs/robustness.md):", "",
           "| strategy | design model | states | first mode [s] design / plant | damping ratio design / plant |",
           "|---|---|---|---|---|"]
    pe = plant["equivalents"]
    for g, dm, _ in rows:
        if dm is None:
            out.append(f"| {g} | none (no prediction model) | - | - | - |")
            continue
        de = dm["equivalents"]
        out.append(f"| {g} | {dm['name']} ({dm['configuration']}) | {dm['n_states']} | "
                   f"{_fmt(de['first_mode_period_s'])} / {_fmt(pe['first_mode_period_s'])} | "
                   f"{_fmt(de['first_mode_damping_ratio'])} / {_fmt(pe['first_mode_damping_ratio'])} |")
    out.append("")
    return out


def _limits_line(limits) -> str:
    """One sentence: the drive's and the pumps' limits that every strategy met on a scenario."""
    if not limits:
        return "Limits: not recorded."
    if isinstance(limits, list):
        return "Limits differ between strategies on this scenario: " + "; ".join(map(str, limits))
    x = limits
    return (f"The same drive and pumps for every strategy: motor torque within {x['motor_torque_limit_Nm'] / 1e3:g} "
            f"kN m, its rate within {x['torque_rate_limit_Nm_per_s'] / 1e3:g} kN m/s, speed reference ramped at "
            f"{x['speed_reference_rate_limit_rad_per_s2']:g} rad/s^2 "
            f"({x['speed_reference_rate_limit_rad_per_s2'] * 30 / math.pi:.3g} rpm/s) up to "
            f"{x['max_speed_reference_rad_per_s']:g} rad/s, drive sample {x['drive_sample_time_s'] * 1e3:g} ms; "
            f"flow {x['min_flow_lps']:.3g}-{x['max_flow_lps']:.3g} L/s at {x['flow_rate_limit_lps_per_s']:g} L/s "
            f"per s, standpipe within {x['pressure_rating_Pa'] / 1e6:g} MPa.")


def _write_csv(path: Path, scenarios, strategies, results) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scenario", "strategy", "status", *KPI_KEYS])
        for s in scenarios:
            for g in strategies:
                res = results[(s.name, g.name)]
                k = res.get("kpis") or {}
                w.writerow([s.name, g.name, res.get("status"),
                            *[";".join(k.get(c) or []) if c == "verdict" else k.get(c) for c in KPI_KEYS]])


def _write_dataset(path: Path, scenarios, strategies, results) -> None:
    """The KPIs as an xarray dataset (netCDF 3 through scipy: no extra library needed to read it)."""
    import xarray as xr
    data = {}
    for key in KPI_KEYS:
        if key == "verdict":        # the failing criteria, ';'-joined ("" when free)
            text = [[";".join((results[(s.name, g.name)].get("kpis") or {}).get("verdict") or []) for g in strategies]
                    for s in scenarios]
            data[key] = (("scenario", "strategy"), np.array(text, dtype=object).astype(str))
            continue
        arr = np.full((len(scenarios), len(strategies)), np.nan)
        for i, s in enumerate(scenarios):
            for j, g in enumerate(strategies):
                k = results[(s.name, g.name)].get("kpis") or {}
                v = k.get(key)
                arr[i, j] = np.nan if v is None else float(v)
        data[key] = (("scenario", "strategy"), arr)
    ds = xr.Dataset(data, coords={"scenario": [s.name for s in scenarios], "strategy": [g.name for g in strategies]},
                    attrs={"title": "stickslip benchmark KPIs", "free_ssi": FREE_SSI,
                           "free_contact_fraction": FREE_CONTACT_FRACTION, "free_speed_error": FREE_SPEED_ERROR,
                           "conventions": "SI units; ssi = (max - min) / (2 mean) of the bit speed"})
    ds.to_netcdf(path, engine="scipy")


def _figures(out: Path, scenarios, strategies, results) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for s in scenarios:
        _trace_figure(plt, out / f"traces_{s.name}.png", s, strategies, results)
    _heatmap(plt, out / "kpi_heatmap.png", scenarios, strategies, results)


def _trace_figure(plt, path: Path, s, strategies, results) -> None:
    """One row per strategy: bit and top-drive speed against the target (rad/s, rpm on the right), and the
    surface torque (kN m); one legend for the figure, above the panels."""
    rpm = 30.0 / math.pi
    fig, axes = plt.subplots(len(strategies), 2, figsize=(12, 1.8 * len(strategies) + 1.2), sharex=True,
                             squeeze=False, gridspec_kw={"width_ratios": (3, 2)})
    for (ax, tq), g in zip(axes, strategies):
        res = results[(s.name, g.name)]
        tr = res.get("trace")
        if tr:
            ax.plot(tr["time"], tr["bit_speed"], color="C3", lw=0.8, label="bit speed")
            ax.plot(tr["time"], tr["top_drive_speed"], color="C0", lw=0.8, label="top-drive speed")
            ax.plot(tr["time"], tr["setpoint"], "k--", lw=0.6, label="driller's target")
            tq.plot(tr["time"], np.asarray(tr["surface_torque"]) / 1e3, color="C1", lw=0.8, label="surface torque")
        ssi = (res.get("kpis") or {}).get("ssi")
        ax.set_title(f"{g.name}: SSI {_fmt(ssi)}" if tr else f"{g.name}: {res.get('error', 'no trace')}",
                     fontsize=8, loc="left")
        ax.set_ylabel("speed [rad/s]", fontsize=7)
        right = ax.secondary_yaxis("right", functions=(lambda w: w * rpm, lambda r: r / rpm))
        right.set_ylabel("[rpm]", fontsize=7)
        right.tick_params(labelsize=7)
        tq.set_ylabel("torque [kN m]", fontsize=7)
        for a in (ax, tq):
            a.tick_params(labelsize=7)
    for a in axes[-1]:
        a.set_xlabel("time [s]", fontsize=8)
    handles = [h for a in axes[0] for h in a.get_lines()]
    fig.legend(handles, [h.get_label() for h in handles], loc="upper center", ncol=len(handles), fontsize=8,
               frameon=False, bbox_to_anchor=(0.5, 1.0 - 0.25 / fig.get_figheight()))
    fig.suptitle(f"{s.name}: {s.description}", fontsize=9, y=1.0 - 0.02 / fig.get_figheight())
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.55 / fig.get_figheight()))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _cell_text(v: float) -> str:
    """A heat-map cell: three significant digits from 0.1 up, two below (0.00022, 0.0029, 1.04); "-" for none."""
    return "-" if math.isnan(v) else f"{v:.3g}" if v >= 0.1 else f"{v:.2g}"


def _heatmap(plt, path: Path, scenarios, strategies, results) -> None:
    """SSI, strategies x scenarios, on a log colour scale (1e-4 to 2) centred on the free threshold (green
    below, red above, marked on the bar), with two or three significant digits in every cell: 0.0002 and
    0.003 read apart."""
    from matplotlib.colors import FuncNorm
    lo, hi = 1e-4, 2.0
    a, b, c = math.log(lo), math.log(FREE_SSI), math.log(hi)

    def forward(v):   # log SSI, piecewise linear: lo -> 0, FREE_SSI -> 0.5, hi -> 1
        x = np.log(np.clip(v, lo, hi))
        return np.where(x < b, 0.5 * (x - a) / (b - a), 0.5 + 0.5 * (x - b) / (c - b))

    def inverse(y):
        y = np.asarray(y, float)
        return np.exp(np.where(y < 0.5, a + 2 * y * (b - a), b + (2 * y - 1) * (c - b)))
    M = np.full((len(strategies), len(scenarios)), np.nan)
    for i, g in enumerate(strategies):
        for j, s in enumerate(scenarios):
            v = (results[(s.name, g.name)].get("kpis") or {}).get("ssi")
            M[i, j] = np.nan if v is None else v
    fig, ax = plt.subplots(figsize=(1.3 * len(scenarios) + 3.4, 0.5 * len(strategies) + 2))
    im = ax.imshow(np.clip(M, lo, hi), cmap="RdYlGn_r", norm=FuncNorm((forward, inverse), lo, hi), aspect="auto")
    ax.set_xticks(range(len(scenarios)), [s.name for s in scenarios], rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(strategies)), [g.name for g in strategies], fontsize=8)
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            ax.text(j, i, _cell_text(M[i, j]), ha="center", va="center", fontsize=7)
    bar = fig.colorbar(im, ax=ax, label=f"SSI, log scale (free below {FREE_SSI})")
    bar.set_ticks([1e-4, 1e-3, 1e-2, 0.05, FREE_SSI, 0.5, 1.0, 2.0])
    bar.set_ticklabels(["1e-4", "1e-3", "0.01", "0.05", f"{FREE_SSI:g} free", "0.5", "1", "2"])
    bar.ax.axhline(FREE_SSI, color="k", lw=1.2)
    ax.set_title("stick-slip index, strategies x scenarios", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
