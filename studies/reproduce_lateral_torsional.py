"""Reproduction of seed 001's five lateral-torsional cases (Fig. 2-4) and the torsion-only model.

The paper ("The effects of lateral-torsional coupling in drill-string
dynamics") simulates five cases from rest for 100 s (Fig. 2 captions):

====  ========  ======  ============
case  coupling  W_ob    Omega
====  ========  ======  ============
1     one-way   160 kN  12.57 rad/s
2     one-way   220 kN  12.57 rad/s
3     two-way   220 kN  12.57 rad/s
4     one-way   160 kN  10.47 rad/s
5     two-way   160 kN  10.47 rad/s
====  ========  ======  ============

plus the uncoupled torsional pendulum ("The W_ob of 220 kN induces severe
torsional vibrations in the uncoupled model ... a lower W_ob does not").
Metrics are taken over the last 30 s (``window_start = 70 s``) with
:func:`toolbox.metrics.compute_metrics`, and every claim of the paper is a
:class:`Check` with an explicit tolerance:

* case 2 sticks: SSI > 0.8, and impacts the wall periodically: 0 < contact fraction < 1;
* cases 1, 4, 5 do not stick: SSI < 0.05; case 3's stick-slip dies out: SSI < 0.05;
* cases 3 and 4 roll backward at -7.60 Hz and -6.33 Hz (within 3 %);
* case 5 whirls forward at the rotary speed Omega / (2 pi) (within 3 %) without contact
  (contact fraction < 0.01);
* torsion only: stick-slip (SSI > 0.8) at 220 kN, none (SSI < 0.05) at 160 kN.

Eq. 13 is reported beside the paper's printed 3.89 Hz: Table 1 gives 3.99 Hz
(T_bit = 0) to 3.98 Hz.  That is a documented discrepancy of the paper, not a
check of the toolbox.

The parameters are the corrected Table 1 (:func:`toolbox.parameters.seed001`:
b0 = 0.0239 m, e = 14 mm inferred, r_c = 22.5 mm).  ``overrides`` changes
parameters for all cases, e.g. ``{"eccentricity": 0.0014}`` (the printed value,
with which the BHA never reaches the wall).  Nothing here is tuned: a claim
that does not reproduce is reported as FAIL with the measured value.

Usage::

    python -m studies.reproduce_lateral_torsional --out-dir out/ [--set eccentricity=0.0014]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time as _time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from toolbox.metrics import compute_metrics, lateral_natural_frequency_hz, rolling_frequency_hz, whirl_spectrogram
from toolbox.parameters import PlantParameters, seed001

__all__ = ["Check", "Case", "CASES", "PAPER_EQ13_HZ", "run", "format_report", "write_figures", "main"]

#: Eq. 13 as printed in the paper (section 3) [Hz].
PAPER_EQ13_HZ = 3.89
#: Length of the analysis window at the end of each run [s].
WINDOW_LENGTH = 30.0
#: Relative tolerance on the whirl frequencies [-].
WHIRL_TOLERANCE = 0.03
#: Output step of the simulations [s].
DT = 1e-3


@dataclass(frozen=True)
class Check:
    """One claim of the paper as an open interval on a metric.

    Attributes
    ----------
    name : str
        Key of the check in the report's ``holds`` mapping.
    claim : str
        The claim and its tolerance, in words.
    metric : str
        Key of :meth:`toolbox.metrics.Metrics.as_dict`.
    lower, upper : float or None
        The check holds if ``lower < value < upper`` (a missing bound is
        unbounded; a ``None`` value never holds).
    """

    name: str
    claim: str
    metric: str
    lower: float | None = None
    upper: float | None = None

    def holds(self, value: float | None) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return (self.lower is None or value > self.lower) and (self.upper is None or value < self.upper)


@dataclass(frozen=True)
class Case:
    """One simulated case.

    Attributes
    ----------
    number : int or None
        The paper's case number (Fig. 2-4); ``None`` for the torsion-only rows.
    label : str
    coupling : {"none", "one-way", "two-way"}
    wob : float
        Weight on bit [N].
    surface_speed : float
        Top-drive speed Omega [rad/s].
    paper_claim : str
        What the paper says about this case.
    checks : tuple of Check
    """

    number: int | None
    label: str
    coupling: str
    wob: float
    surface_speed: float
    paper_claim: str
    checks: tuple[Check, ...] = ()

    @property
    def key(self) -> str:
        """``case1`` .. ``case5``, or ``torsion-220kN-12.57`` for the torsion-only rows."""
        if self.number is not None:
            return f"case{self.number}"
        return f"torsion-{self.wob / 1e3:.0f}kN-{self.surface_speed:.2f}"


def _no_stick(what: str = "no stick-slip") -> Check:
    return Check("no_stick_slip", f"{what}: SSI < 0.05", "ssi", upper=0.05)


def _sticks() -> Check:
    return Check("stick_slip", "severe stick-slip: SSI > 0.8", "ssi", lower=0.8)


def _whirl(target: float, what: str) -> Check:
    lo, hi = sorted((target * (1 - WHIRL_TOLERANCE), target * (1 + WHIRL_TOLERANCE)))
    return Check("whirl_frequency", f"{what} at {target:+.2f} Hz (within {WHIRL_TOLERANCE:.0%})",
                 "whirl_frequency_hz", lower=lo, upper=hi)


_F5 = 10.47 / (2 * math.pi)

CASES: tuple[Case, ...] = (
    Case(1, "case 1: one-way, 160 kN @ 12.57 rad/s", "one-way", 160e3, 12.57,
         "a lower W_ob does not present meaningful torsional vibrations",
         (_no_stick(),)),
    Case(2, "case 2: one-way, 220 kN @ 12.57 rad/s", "one-way", 220e3, 12.57,
         "severe stick-slip; periodic collisions with the wall driven by the slip-phase speed peaks "
         "(Fig. 2c, 3a); stick-phase whirl near Eq. 13's 3.89 Hz (Fig. 4a)",
         (_sticks(),
          Check("periodic_impacts", "periodic impacts: 0 < contact fraction < 1", "contact_fraction",
                lower=0.0, upper=1.0))),
    Case(3, "case 3: two-way, 220 kN @ 12.57 rad/s", "two-way", 220e3, 12.57,
         "the lateral impacts interrupt the stick-slip; steady contact and backward rolling whirl at "
         "-7.60 Hz (Eq. 14; Fig. 3b, 4b)",
         (_no_stick("stick-slip dies out"), _whirl(-7.60, "backward rolling whirl"))),
    Case(4, "case 4: one-way, 160 kN @ 10.47 rad/s", "one-way", 160e3, 10.47,
         "no stick-slip; contact and backward rolling whirl at -6.33 Hz (Fig. 3c, 4c)",
         (_no_stick(), _whirl(-6.33, "backward rolling whirl"))),
    Case(5, "case 5: two-way, 160 kN @ 10.47 rad/s", "two-way", 160e3, 10.47,
         "no stick-slip; the BHA returns near the centre: contact-less forward whirl (Fig. 3d, 4d)",
         (_no_stick(), _whirl(_F5, "forward whirl at Omega/(2 pi)"),
          Check("no_contact", "no contact in steady state: contact fraction < 0.01", "contact_fraction",
                upper=0.01))),
    Case(None, "torsion only, 220 kN @ 12.57 rad/s", "none", 220e3, 12.57,
         "220 kN induces severe torsional vibrations in the uncoupled model", (_sticks(),)),
    Case(None, "torsion only, 220 kN @ 10.47 rad/s", "none", 220e3, 10.47,
         "220 kN induces severe torsional vibrations in the uncoupled model", (_sticks(),)),
    Case(None, "torsion only, 160 kN @ 12.57 rad/s", "none", 160e3, 12.57,
         "a lower W_ob does not present meaningful torsional vibrations", (_no_stick(),)),
    Case(None, "torsion only, 160 kN @ 10.47 rad/s", "none", 160e3, 10.47,
         "a lower W_ob does not present meaningful torsional vibrations", (_no_stick(),)),
)


def _select(cases: Iterable[Case | int | str] | None) -> tuple[Case, ...]:
    if cases is None:
        return CASES
    by_key = {c.key: c for c in CASES}
    by_number = {c.number: c for c in CASES if c.number is not None}
    out = []
    for item in cases:
        if isinstance(item, Case):
            out.append(item)
        elif isinstance(item, (int, np.integer)) and not isinstance(item, bool) and int(item) in by_number:
            out.append(by_number[int(item)])
        elif isinstance(item, str) and item in by_key:
            out.append(by_key[item])
        elif isinstance(item, str) and item.isdigit() and int(item) in by_number:
            out.append(by_number[int(item)])
        else:
            raise ValueError(f"unknown case {item!r} (known: 1-5 or {', '.join(by_key)})")
    if not out:
        raise ValueError("no cases selected")
    return tuple(out)


def _case_dict(case: Case) -> dict[str, Any]:
    d = asdict(case)
    d["key"] = case.key
    d["checks"] = [asdict(c) for c in case.checks]
    return d


def run(params: PlantParameters | None = None, out_dir: str | Path | None = None,
        cases: Iterable[Case | int | str] | None = None, duration: float = 100.0,
        overrides: dict[str, float] | None = None, *, window_start: float | None = None,
        keep_results: bool = False, progress: bool = False) -> dict[str, Any]:
    """Simulate the cases from rest and check the paper's claims.

    Parameters
    ----------
    params : PlantParameters, optional
        Base parameters; default :func:`toolbox.parameters.seed001` (corrected Table 1).
    out_dir : str or Path, optional
        If given, the figures (``fig2_time_histories.png``, ``fig3_orbits.png``,
        ``fig4_whirl_spectrograms.png``) and ``report.json`` are written there.
    cases : iterable of Case, int or str, optional
        Subset of :data:`CASES` (objects, paper numbers 1-5 or keys); default all.
    duration : float
        Simulated time from rest [s] (the paper: 100 s).
    overrides : dict, optional
        Parameter name -> value applied to every case (e.g. ``{"eccentricity": 0.0014}``).
        ``wob`` and ``surface_speed`` are set by the cases and cannot be overridden.
    window_start : float, optional
        Start of the metrics window [s]; default ``duration - 30`` (70 s for 100 s).
    keep_results : bool
        Also return the :class:`~toolbox.simulation.SimulationResult` objects under
        ``"results"`` (not JSON-serialisable).
    progress : bool
        Show a progress bar over the cases on standard error (tqdm).

    Returns
    -------
    dict
        ``cases``: key -> {``case``, ``paper_claim``, ``metrics`` (Metrics.as_dict), ``checks``
        (list of {name, claim, metric, value, holds}), ``holds`` (name -> bool), ``all_hold``,
        ``transient`` (whole-run max bit speed [rad/s], first contact time [s]),
        ``wall_time_s``}; ``eq13`` (computed vs printed); ``all_hold``; ``duration``,
        ``window_start``, ``overrides``; ``figures`` (paths written).
    """
    from toolbox.model import ModelConfig, build_model
    from toolbox.simulation import Simulator

    selected = _select(cases)
    overrides = dict(overrides or {})
    for name in ("wob", "surface_speed"):
        if name in overrides:
            raise ValueError(f"overrides: '{name}' is set by each case; choose cases instead")
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration = {duration!r} s: must be finite and > 0")
    if window_start is None:
        window_start = max(0.0, duration - WINDOW_LENGTH)
    base = (params or seed001())
    base = base.replace(**overrides) if overrides else base

    simulators: dict[str, Simulator] = {}
    results: dict[str, Any] = {}
    report_cases: dict[str, Any] = {}
    from tqdm import tqdm
    bar = tqdm(total=len(selected) + (out_dir is not None), desc="reproduce lateral-torsional", unit="step",
               file=sys.stderr, disable=not progress, dynamic_ncols=True, leave=False)
    for case in selected:
        bar.set_postfix_str(case.key)
        p = base.replace(wob=case.wob, surface_speed=case.surface_speed)
        if case.coupling not in simulators:
            simulators[case.coupling] = Simulator(build_model(ModelConfig(coupling=case.coupling)), dt=DT)
        start = _time.perf_counter()
        res = simulators[case.coupling].run(p, duration, metadata={"case": case.key})
        wall = _time.perf_counter() - start
        metrics = compute_metrics(res, window_start=window_start).as_dict()
        checks = []
        for chk in case.checks:
            value = metrics.get(chk.metric)
            checks.append({"name": chk.name, "claim": chk.claim, "metric": chk.metric, "value": value,
                           "holds": chk.holds(value)})
        first_contact = None
        if res.has("contact_force"):
            hit = np.flatnonzero(np.asarray(res["contact_force"]) > metrics["contact_force_threshold"])
            first_contact = float(res.time[hit[0]]) if len(hit) else None
        report_cases[case.key] = {
            "case": _case_dict(case),
            "paper_claim": case.paper_claim,
            "metrics": metrics,
            "checks": checks,
            "holds": {c["name"]: c["holds"] for c in checks},
            "all_hold": all(c["holds"] for c in checks),
            "transient": {"max_bit_speed": float(np.max(res["bit_speed"])), "first_contact_time": first_contact},
            "wall_time_s": wall,
        }
        results[case.key] = res
        bar.update()

    p220 = base.replace(wob=220e3, surface_speed=12.57)
    case2 = report_cases.get("case2")
    eq13 = {
        "paper_hz": PAPER_EQ13_HZ,
        "table1_hz_bit_torque_zero": lateral_natural_frequency_hz(p220, include_bit_torque=False),
        "table1_hz_at_12_57": lateral_natural_frequency_hz(p220, 12.57),
        "eq14_hz_at_12_57": rolling_frequency_hz(p220, 12.57),
        "eq14_hz_at_10_47": rolling_frequency_hz(p220, 10.47),
        "case2_whirl_hz": None if case2 is None else case2["metrics"]["whirl_frequency_hz"],
        "note": ("Eq. 13 with Table 1 gives ~3.99 Hz (T_bit = 0) to 3.98 Hz, not the printed 3.89 Hz; the "
                 "simulated stick-phase whirl (case 2) sits near -4.0 Hz. A discrepancy of the paper, "
                 "not a check of the toolbox."),
    }
    report: dict[str, Any] = {
        "duration": float(duration), "window_start": float(window_start), "overrides": overrides,
        "cases": report_cases, "eq13": eq13,
        "all_hold": all(c["all_hold"] for c in report_cases.values()),
        "figures": [],
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        bar.set_postfix_str("figures")
        report["figures"] = [str(f) for f in write_figures(results, base, out, window_start=window_start)]
        bar.update()
        (out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    bar.close()
    if keep_results:
        report["results"] = results
    return report


# ------------------------------------------------------------------------------------------------
# Terminal report
# ------------------------------------------------------------------------------------------------
def _fmt(value: float | None, spec: str, scale: float = 1.0) -> str:
    if value is None:
        width = "".join(ch for ch in spec.split(".")[0] if ch.isdigit())
        return "-".rjust(int(width) if width else 1)
    return format(value * scale, spec)


def format_report(report: dict[str, Any]) -> str:
    """The report as terminal tables: metrics per case, then each paper claim with PASS/FAIL."""
    lines = []
    head = (f"{'case':<22} {'coupling':<8} {'WOB':>6} {'Omega':>6} {'SSI':>7} {'creep':>9} "
            f"{'period':>8} {'min w':>6} {'max w':>6} {'whirl':>8} {'contact':>7} {'r_max':>8}")
    units = (f"{'':<22} {'':<8} {'kN':>6} {'rad/s':>6} {'-':>7} {'<0.5rad/s':>9} "
             f"{'s':>8} {'rad/s':>6} {'rad/s':>6} {'Hz':>8} {'-':>7} {'mm':>8}")
    lines.append(f"Seed 001 lateral-torsional reproduction: {report['duration']:g} s from rest, metrics on "
                 f"t >= {report['window_start']:g} s" + (f"; overrides {report['overrides']}" if report["overrides"]
                                                        else ""))
    lines.append(head)
    lines.append(units)
    lines.append("-" * len(head))
    for key, c in report["cases"].items():
        m, case = c["metrics"], c["case"]
        name = key if case["number"] is None else f"case {case['number']}"
        lines.append(
            f"{name:<22} {case['coupling']:<8} {case['wob'] / 1e3:>6.0f} {case['surface_speed']:>6.2f} "
            f"{_fmt(m['ssi'], '7.3f')} {_fmt(m['stick_fraction_creep'], '9.3f')} "
            f"{_fmt(m['stick_slip_period'], '8.3f')} {_fmt(m['min_bit_speed'], '6.2f')} "
            f"{_fmt(m['max_bit_speed'], '6.2f')} {_fmt(m['whirl_frequency_hz'], '+8.3f')} "
            f"{_fmt(m['contact_fraction'], '7.3f')} {_fmt(m['max_radial_displacement'], '8.2f', 1e3)}")
    lines.append("creep: share of the window with the bit below 0.5 rad/s (4.8 rpm), the stick phase: the tanh law "
                 "creeps at 0.1-0.2 rad/s instead of stopping, so a 0.1 rad/s threshold sees no stick")
    lines.append("")
    head2 = f"{'case':<22} {'paper claim (check)':<58} {'measured':>10}  result"
    lines.append(head2)
    lines.append("-" * len(head2))
    for key, c in report["cases"].items():
        case = c["case"]
        name = key if case["number"] is None else f"case {case['number']}"
        for chk in c["checks"]:
            value = chk["value"]
            lines.append(f"{name:<22} {chk['claim']:<58} {_fmt(value, '10.4g')}  "
                         f"{'PASS' if chk['holds'] else 'FAIL'}")
    e = report["eq13"]
    lines.append("")
    lines.append(f"Eq. 13 (not a check): paper prints {e['paper_hz']:.2f} Hz; Table 1 gives "
                 f"{e['table1_hz_bit_torque_zero']:.3f} Hz (T_bit = 0), {e['table1_hz_at_12_57']:.3f} Hz "
                 f"(T_bit at 12.57 rad/s)" + ("" if e["case2_whirl_hz"] is None else
                                              f"; case 2 dominant whirl {e['case2_whirl_hz']:+.3f} Hz"))
    lines.append(f"Eq. 14: {e['eq14_hz_at_12_57']:+.3f} Hz at 12.57 rad/s, {e['eq14_hz_at_10_47']:+.3f} Hz at "
                 f"10.47 rad/s (paper: -7.60, -6.33)")
    n_pass = sum(chk["holds"] for c in report["cases"].values() for chk in c["checks"])
    n_all = sum(len(c["checks"]) for c in report["cases"].values())
    lines.append(f"{n_pass}/{n_all} claims reproduced" + ("" if report["all_hold"] else " (FAIL above)"))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# Figures
# ------------------------------------------------------------------------------------------------
_COLOURS = {"case1": "C0", "case2": "C1", "case3": "C2", "case4": "C3", "case5": "C4"}
_LATERAL = ("case1", "case2", "case3", "case4", "case5")
#: torsion-only reference lines: 220 kN black dashed, 160 kN grey dotted, drawn over the cases
_REFERENCE_STYLE = {220e3: {"color": "k", "ls": (0, (5, 3)), "lw": 0.9},
                    160e3: {"color": "0.45", "ls": (0, (1, 1.5)), "lw": 1.3}}
_RPM = 30.0 / math.pi


def _conditions(res) -> str:
    """``one-way, 220 kN, 12.57 rad/s (120 rpm)`` from a result's parameters and model."""
    P = res.parameters
    return (f"{res.model.get('coupling', '?')}, {P['wob'] / 1e3:g} kN, {P['surface_speed']:.4g} rad/s "
            f"({P['surface_speed'] * _RPM:.0f} rpm)")


def _label(key: str, res) -> str:
    if key.startswith("case"):
        return f"case {key[4:]}: {_conditions(res)}"
    return f"torsion only, {res.parameters['wob'] / 1e3:g} kN"


def write_figures(results: dict[str, Any], params: PlantParameters, out_dir: Path,
                  window_start: float = 70.0, nperseg: int = 2048) -> list[Path]:
    """Figures like the paper's Fig. 2-4 from the simulated ``results`` (key -> SimulationResult).

    * ``fig2_time_histories.png``: bit speed (rpm on the right axis), surface torque and radial
      displacement of cases 1-3 (12.57 rad/s) and 4-5 (10.47 rad/s), with the torsion-only rows as
      reference lines (220 kN black dashed, 160 kN grey dotted) drawn over the cases;
    * ``fig3_orbits.png``: the orbit of every lateral case over the metrics window, the clearance
      circle drawn on top;
    * ``fig4_whirl_spectrograms.png``: whirl spectrograms on one colour scale (with its colour bar),
      Eq. 13 and Eq. 14 evaluated along the run.

    Returns the paths written; a figure whose cases were not run is skipped.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written: list[Path] = []
    r_c = params["radial_clearance"]

    # Fig. 2: bit speed, surface torque and radial displacement vs time.
    groups = {12.57: ("case1", "case2", "case3"), 10.47: ("case4", "case5")}
    if results:
        fig, axes = plt.subplots(3, 2, figsize=(13, 10), sharex=True)
        for col, (omega, keys) in enumerate(groups.items()):
            ax_w, ax_t, ax_r = axes[:, col]
            peak = [1.0]
            for key in keys:
                if key in results:
                    res = results[key]
                    c = _COLOURS[key]
                    ax_w.plot(res.time, res["bit_speed"], color=c, lw=1.0, label=_label(key, res))
                    ax_t.plot(res.time, res["surface_torque"] / 1e3, color=c, lw=1.0)
                    ax_r.plot(res.time, 1e3 * res["radial_displacement"], color=c, lw=0.6)
                    peak.append(float(np.max(res["bit_speed"])))
            for key, res in results.items():  # the references on top, so none hides under a case
                if key.startswith("torsion") and key.endswith(f"{omega:.2f}"):
                    style = _REFERENCE_STYLE.get(res.parameters["wob"], {"color": "0.3", "ls": "-.", "lw": 0.9})
                    same = [k for k in keys if k in results and results[k].model.get("coupling") == "one-way"
                            and results[k].parameters["wob"] == res.parameters["wob"]]
                    note = f" (= {', '.join('case ' + k[4:] for k in same)}: one-way leaves the torsion unchanged)" \
                        if same else ""
                    ax_w.plot(res.time, res["bit_speed"], zorder=4, label=_label(key, res) + note, **style)
                    ax_t.plot(res.time, res["surface_torque"] / 1e3, zorder=4, **style)
                    peak.append(float(np.max(res["bit_speed"])))
            ax_r.axhline(1e3 * r_c, color="k", lw=0.9, ls=":", zorder=4, label=f"clearance $r_c$ = {1e3 * r_c:.1f} mm")
            head = f"$\\Omega$ = {omega} rad/s ({omega * _RPM:.0f} rpm)"
            ax_w.set_title(f"({'ab'[col]}) bit speed, {head}")
            ax_t.set_title(f"({'cd'[col]}) surface torque, {head}")
            ax_r.set_title(f"({'ef'[col]}) radial displacement of the BHA, {head}")
            ax_w.set_ylabel("bit speed [rad/s]")
            rpm = ax_w.secondary_yaxis("right", functions=(lambda w: w * _RPM, lambda n: n / _RPM))
            rpm.set_ylabel("[rpm]")
            ax_w.set_ylim(-1.0, 1.55 * max(peak))  # room for the legend above the traces
            ax_t.set_ylabel("surface torque [kN m]")
            ax_r.set_ylabel("r [mm]")
            ax_r.set_xlabel("time [s]")
            ax_w.legend(fontsize=7, loc="upper center", ncol=1, framealpha=0.9)
            ax_r.legend(fontsize=7, loc="lower right", framealpha=0.9)
            for ax in (ax_w, ax_t, ax_r):
                ax.grid(True, alpha=0.3)
        fig.suptitle("Fig. 2: start-up from rest; torsion-only rows: 220 kN black dashed, 160 kN grey dotted",
                     fontsize=10)
        fig.tight_layout()
        path = out_dir / "fig2_time_histories.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    lateral = [k for k in _LATERAL if k in results]
    if lateral:
        from toolbox.metrics import compute_metrics
        # Fig. 3: steady orbits, the clearance circle on top.
        fig, axes = plt.subplots(2, 3, figsize=(13, 9))
        circle = np.linspace(0, 2 * np.pi, 400)
        lim = 1.15e3 * r_c
        for ax, key in zip(axes.flat, _LATERAL):
            if key not in results:
                ax.set_visible(False)
                continue
            res = results[key]
            w = res.window(window_start)
            m = compute_metrics(res, window_start=window_start)
            ax.plot(1e3 * w["x"], 1e3 * w["y"], color=_COLOURS[key], lw=0.4)
            ax.plot(1e3 * r_c * np.cos(circle), 1e3 * r_c * np.sin(circle), color="k", ls=(0, (4, 3)), lw=0.9,
                    zorder=5)
            whirl = "-" if m.whirl_frequency_hz is None else f"{m.whirl_frequency_hz:+.2f} Hz"
            ssi = "-" if m.ssi is None else f"{m.ssi:.3g}"
            ax.set_title(f"{_label(key, res)}\nSSI {ssi}, whirl {whirl}, contact "
                         f"{100 * (m.contact_fraction or 0):.0f} %", fontsize=9)
            ax.set_aspect("equal")
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_xlabel("x [mm]")
            ax.set_ylabel("y [mm]")
        axes.flat[-1].set_visible(False)
        fig.suptitle(f"Fig. 3: BHA orbits, t >= {window_start:g} s (dashed: clearance {1e3 * r_c:.1f} mm)")
        fig.tight_layout()
        path = out_dir / "fig3_orbits.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

        # Fig. 4: whirl spectrograms on one colour scale, Eq. 13 and Eq. 14 evaluated along the run.
        specs = {}
        for key in lateral:
            res = results[key]
            f, t, S = whirl_spectrogram(res, nperseg=min(nperseg, len(res.time)))
            band = np.abs(f) <= 15.0
            specs[key] = (f[band], t, 10 * np.log10(S[band] + 1e-30))
        vmax = max(float(v[2].max()) for v in specs.values())
        fig, axes = plt.subplots(2, 3, figsize=(15, 8.5), sharey=True, layout="constrained")
        mesh = None
        for ax, key in zip(axes.flat, _LATERAL):
            if key not in results:
                ax.set_visible(False)
                continue
            res = results[key]
            f, t, level = specs[key]
            ax.set_title(_label(key, res), fontsize=9)
            ax.set_xlabel("time [s]")
            ax.set_ylabel("whirl frequency [Hz] (< 0: backward)")
            mesh = ax.pcolormesh(t, f, level, shading="auto", cmap="viridis", vmin=vmax - 60, vmax=vmax)
            n = min(nperseg, len(res.time))
            speed = np.convolve(res["bit_speed"], np.ones(n) / n, mode="same")
            speed_t = np.interp(t, res.time, speed)
            p = params.replace(wob=res.parameters["wob"], surface_speed=res.parameters["surface_speed"])
            k = np.asarray(p.lateral_stiffness(speed_t), float)
            f13 = np.sqrt(np.maximum(k, 0.0) / p["bha_mass"]) / (2 * np.pi)
            f14 = np.array([rolling_frequency_hz(p, s) for s in speed_t])
            ax.plot(t, f13, "w--", lw=1.0, label="Eq. 13 $\\pm\\omega_{n1}$")
            ax.plot(t, -f13, "w--", lw=1.0)
            ax.plot(t, f14, "r-", lw=1.0, label="Eq. 14 rolling")
            ax.set_ylim(-15, 15)
            ax.legend(fontsize=7, loc="upper right")
        host = axes.flat[-1]  # the sixth slot holds the colour bar, beside the panels
        host.set_visible(True)
        host.axis("off")
        if mesh is not None:
            cax = host.inset_axes([0.02, 0.0, 0.07, 1.0])
            fig.colorbar(mesh, cax=cax, label="PSD of z = x + i y [dB re 1 m$^2$/Hz], one scale for all panels")
            host.text(0.42, 0.5, "white dashed: Eq. 13, $\\pm$ the lateral\nnatural frequency at the bit speed\n\n"
                      "red: Eq. 14, backward rolling\nat the bit speed\n\n< 0 Hz: backward whirl", transform=host.transAxes,
                      va="center", fontsize=9)
        fig.suptitle("Fig. 4: whirl spectrograms (2.05 s segments); the white dashed lines are Eq. 13, the red "
                     "Eq. 14", fontsize=10)
        path = out_dir / "fig4_whirl_spectrograms.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """``python -m studies.reproduce_lateral_torsional``: run, print the table, exit 1 if a claim fails."""
    parser = argparse.ArgumentParser(prog="python -m studies.reproduce_lateral_torsional",
                                     description="Reproduce seed 001's five lateral-torsional cases.")
    parser.add_argument("--out-dir", help="write figures and report.json here")
    parser.add_argument("--duration", type=float, default=100.0, help="simulated time [s] (default 100)")
    parser.add_argument("--cases", nargs="+", help="subset: 1-5 or torsion-... keys (default all)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                        help="override a parameter for all cases (SI), e.g. eccentricity=0.0014")
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of the table")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.overrides:
        name, sep, text = item.partition("=")
        if not sep:
            parser.error(f"--set {item!r}: expected NAME=VALUE")
        overrides[name.strip()] = float(text)
    report = run(out_dir=args.out_dir, cases=args.cases, duration=args.duration, overrides=overrides)
    print(json.dumps(report, indent=2, sort_keys=True) if args.json else format_report(report))
    return 0 if report["all_hold"] else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
