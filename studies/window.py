"""The speed window (issue 16): per speed at a WOB, what the coupled model says and what the simulation does.

``stickslip window --wob N [--rpm-range MIN:MAX:N] [--coupling one-way|two-way] [--strategy NAME] [--json]``.

Per speed of the grid (default 60-150 rpm in 10 rpm steps):

* the analysis (:func:`toolbox.whirl.analyse_speed`): torsional stability of the drilling equilibrium, the
  lateral critical speed, the synchronous unbalance orbit against the clearance, whether backward rolling
  (Eq. 14) can sustain itself;
* the simulated outcome: a closed-loop start from rest at that set point under the strategy (default
  ``nmpc`` with the EKF), 100 s, judged by the verdict of :func:`toolbox.metrics.verdict`.

The simulation decides (the lateral outcome is set by the start-up transient, not by a steady orbit); the
analysis explains, and where the two disagree the report says so.  ``safe_rpm`` are the intervals of
consecutive speeds whose simulation ends free.  Each simulated speed is one case of the sweep engine, its
result a file keyed by the plant, the rig, the WOB, the speed, the strategy and :data:`studies.sweep.STRATEGY_REVISION`
(``out/window/cases``): a window asked for again -- by this command, by ``closed-loop --rpm-window``, by the
envelope -- is read back, not run again.  The revision is raised whenever a built-in strategy's behaviour
changes, so that a cache of the old code is never read back as the new one's outcome.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from controllers.speed_advisor import SpeedWindow, safe_intervals
from toolbox.parameters import PlantParameters
from toolbox.whirl import analyse_speed, lateral_critical_speed

from .sweep import SweepCase, case_key, run_sweep

__all__ = ["DEFAULT_RPM_RANGE", "DEFAULT_WINDOW_DIR", "SIM_KEYS", "run_window", "speed_window_for",
           "describe_outcome", "window_figure"]

RPM = math.pi / 30.0
DEFAULT_RPM_RANGE = (60.0, 150.0, 10)
DEFAULT_WINDOW_DIR = "out/window"
#: What a window keeps of each simulated run (closed_loop_metrics' keys).
SIM_KEYS = ("ssi", "contact_fraction", "whirl_frequency_hz", "backward_whirl", "max_radial_displacement",
            "impacts_per_minute", "mean_bit_speed", "bit_speed_error", "fallback_steps", "free", "verdict",
            "verdict_reasons", "status", "wall_time_s", "speed_setpoint_log")


def whirl_reports(k: dict) -> list[dict]:
    """The moves of a run's speed advisor on reported whirl (its ``speed_setpoint_log``)."""
    return [e for e in (k.get("speed_setpoint_log") or []) if e["reason"].startswith("telemetry reports whirl")]


def describe_outcome(k: dict) -> str:
    """What a simulated run did, in words, from its KPIs: "ends free ...", "ends rolling on the wall, ...", or
    "rolls on the wall until ..." for a run that ended free only after leaving whirl."""
    if k.get("free"):
        whirl = k.get("whirl_frequency_hz")
        text = "ends free" + ("" if whirl is None else f" (whirl {whirl:+.3g} Hz, orbit up to "
                                                        f"{1e3 * (k.get('max_radial_displacement') or 0):.3g} mm)")
        seen = whirl_reports(k)
        if seen:
            detail = seen[0]["reason"].split("(", 1)[1].split(")")[0]
            text = (f"whirls on the wall until the telemetry reports it at t = {seen[0]['t']:.0f} s ({detail}); "
                    f"{text} only after leaving it")
        return text
    parts = []
    failing = set(k.get("verdict") or [])
    contact, whirl = k.get("contact_fraction") or 0.0, k.get("whirl_frequency_hz")
    if "stick-slip" in failing:
        parts.append(f"in stick-slip (SSI {k['ssi']:.3g})" if k.get("ssi") is not None else "with the bit stopped")
    if contact >= 0.95 and whirl is not None and whirl < 0:
        parts.append(f"rolling on the wall, backward whirl at {whirl:.3g} Hz")
    else:
        if "sustained contact" in failing:
            ipm = k.get("impacts_per_minute")
            parts.append(f"with impacts ({ipm:.0f} a minute, contact {100 * contact:.0f} %)" if ipm
                         else f"in contact {100 * contact:.0f} % of the time")
        if "backward whirl" in failing:
            parts.append(f"in backward whirl at {whirl:.3g} Hz")
    if "bit speed off set point" in failing:
        parts.append(f"with the bit {100 * (k.get('bit_speed_error') or 0):+.0f} % off its set point")
    if "run incomplete" in failing:
        parts.append("with the run incomplete")
    return "ends " + (", ".join(parts) or "not free")


def _sim_cases(base, wobs, rpms) -> list[SweepCase]:
    cases = []
    for w in wobs:
        for r in rpms:
            params = base.params.replace(wob=float(w), surface_speed=float(r) * RPM)
            # tuned at the speed it runs (a run that chooses this set point is tuned there too), unless the
            # strategy has a fixed design point (the envelope's); the key leaves out the driller's target
            # a start from rest at a constant set point: no operating sequence, set-point steps, events or faults
            case = dataclasses.replace(base, params=params, rpm_window=None, speed_setpoint=None, events=(),
                                       faults=(), label=f"window/{w / 1e3:g}kN/{r:g}rpm",
                                       **({"schedule": None} if hasattr(base, "schedule") else {}))
            key = case_key("window", base.controller, base.estimator, f"{w / 1e3:g}kN", f"{r:g}rpm", base.coupling,
                           base.duration, base.seed, base.flow, params.as_dict(),
                           None if base.design_params is None else base.design_params.as_dict(), base.rig.as_dict(),
                           sorted(base.controller_options.items()),
                           *([] if getattr(base, "string", None) is None else [base.string.describe()]))
            cases.append(SweepCase(key, {"wob": float(w), "rpm": float(r)}, case))
    return cases


def run_window(params: PlantParameters, wobs: Sequence[float], rpms: Sequence[float], base, simulate, *,
               out_dir: str | Path = DEFAULT_WINDOW_DIR, workers: int | None = None, scheduler: str | None = None,
               progress: bool = True, resume: bool = True) -> dict:
    """The window over ``wobs`` [N] x ``rpms`` [rpm] (module notes); returns the JSON report.

    ``base`` is the closed-loop case (:class:`studies.closed_loop_study.ClosedLoopCase`) to simulate at each point,
    its WOB and speed replaced by the grid's; ``simulate(case) -> dict`` runs one (module-level, for the worker
    processes: :func:`studies.closed_loop_study.window_case`).
    """
    coupling = base.coupling
    if coupling not in ("one-way", "two-way"):
        raise ValueError(f"--coupling {coupling}: the window needs the lateral plant (one-way or two-way)")
    rpms = [float(r) for r in rpms]
    wobs = [float(w) for w in wobs]
    cases = _sim_cases(base, wobs, rpms)
    sweep = run_sweep(cases, simulate, out_dir, workers=workers, scheduler=scheduler, progress=progress,
                      desc=f"window ({base.controller})", resume=resume)
    per_wob = []
    agree = total = 0
    disagreements = []
    for w in wobs:
        p = params.replace(wob=w)
        wc = lateral_critical_speed(p.replace(surface_speed=rpms[0] * RPM), coupling)
        speeds = []
        for r in rpms:
            c = next(c for c in cases if c.labels == {"wob": w, "rpm": r})
            sim = dict(sweep.results[c.key])
            if sim.get("status") != "failed":
                sim["outcome"] = describe_outcome(sim)     # from the KPIs: the cache keeps numbers, not words
            a = analyse_speed(p, r, coupling, critical_speed=wc)
            sim_free = bool(sim.get("free")) and sim.get("status") == "completed"
            entry = {**a.as_dict(), "simulated": sim, "simulated_free": sim_free,
                     "simulated_clean": sim_free and not whirl_reports(sim)}
            reasons = [f"simulated: {sim.get('outcome', 'failed: ' + str(sim.get('error', '')))}"] + a.reasons()
            total += 1
            # the analysis is judged against the clean outcome: a run that ended free only after a spell rolling
            # on the wall did roll, as "rolling possible" warned
            if a.safe == entry["simulated_clean"]:
                agree += 1
                entry["agreement"] = True
            else:
                entry["agreement"] = False
                why = ("the analysis calls it safe, the simulation does not end free without whirl" if a.safe else
                       "the analysis calls it unsafe (" + "; ".join(x.removeprefix("analysis: ").split(" (")[0]
                                                                   for x in a.reasons())
                       + "), the simulation ends free without whirl")
                reasons.append(f"disagreement: {why}")
                disagreements.append({"wob": w, "rpm": r, "reason": why})
            entry["reasons"] = reasons
            speeds.append(entry)
        per_wob.append({"wob": w, "critical_speed_rpm": wc / RPM, "speeds": speeds,
                        "safe_rpm": safe_intervals(rpms, [s["simulated_free"] for s in speeds]),
                        "clean_rpm": safe_intervals(rpms, [s["simulated_clean"] for s in speeds])})
    report = {"strategy": base.controller, "estimator": base.estimator, "coupling": base.coupling,
              "duration_s": base.duration, "wob_N": wobs, "rpm": rpms,
              "safe_rpm": per_wob[0]["safe_rpm"] if len(wobs) == 1 else [x["safe_rpm"] for x in per_wob],
              "per_wob": per_wob, "agreement": agree / total if total else None, "agreements": agree,
              "points": total, "disagreements": disagreements, "ran": sweep.ran, "skipped_done": sweep.skipped,
              "wall_time_s": sweep.wall_time_s, "cache": str(Path(out_dir) / "cases")}
    return report


def speed_window_for(report: dict, index: int = 0) -> SpeedWindow:
    """The :class:`~controllers.speed_advisor.SpeedWindow` of one WOB of a :func:`run_window` report."""
    x = report["per_wob"][index]
    return SpeedWindow(wob=x["wob"], rpm=tuple(s["rpm"] for s in x["speeds"]),
                       safe=tuple(s["simulated_free"] for s in x["speeds"]),
                       outcomes=tuple(s["simulated"].get("outcome", "ends in a failed run") for s in x["speeds"]),
                       strategy=report["strategy"], clean=tuple(s["simulated_clean"] for s in x["speeds"]))


def _edges(v: np.ndarray, half: float) -> np.ndarray:
    """Cell edges around the grid values ``v`` (``half`` either side of a single value)."""
    if len(v) == 1:
        return np.array([v[0] - half, v[0] + half])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def window_figure(report: dict, path: str | Path) -> Path:
    """A WOB x rpm map of the simulated regions (free, free after whirl, stick-slip, whirl/contact, both) with the
    analysis' marks."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    rpms, wobs = np.asarray(report["rpm"]), np.asarray(report["wob_N"])
    region = np.zeros((len(wobs), len(rpms)), int)
    for j, x in enumerate(report["per_wob"]):
        for k, s in enumerate(x["speeds"]):
            f = set(s["simulated"].get("verdict") or ["run incomplete"])
            stick, whirl = "stick-slip" in f, bool({"backward whirl", "sustained contact"} & f)
            region[j, k] = (0 if s["simulated_clean"] else 1 if s["simulated_free"] else
                            4 if stick and whirl else 2 if stick else 3 if whirl else 5)
    fig, ax = plt.subplots(figsize=(8.0, 1.6 + 0.6 * len(wobs)))
    colours = ListedColormap(["#4daf4a", "#b8e186", "#e41a1c", "#377eb8", "#984ea3", "#bbbbbb"])
    ax.pcolormesh(_edges(rpms, 5.0), _edges(wobs / 1e3, 10.0), region, cmap=colours, vmin=-0.5, vmax=5.5)
    names = ("free", "free after\nwhirl", "stick-slip", "whirl", "both", "other")
    for j, x in enumerate(report["per_wob"]):
        for k, s in enumerate(x["speeds"]):
            mark = ("R" if s["rolling_possible"] else "") + ("" if s["torsion_stable"] else "U")
            ax.text(rpms[k], wobs[j] / 1e3, f"{names[region[j, k]]}\n{mark}", ha="center", va="center", fontsize=6)
    ax.set_xlabel("set point [rpm]")
    ax.set_ylabel("WOB [kN]")
    ax.set_title(f"speed window under {report['strategy']} ({report['coupling']}): simulated outcome\n"
                 "R = rolling can sustain itself, U = torsionally unstable equilibrium (analysis)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)          # (the caller made the directory)
    plt.close(fig)
    return Path(path)
