"""Envelope maps: the share of a WOB x rpm grid that is free of stick-slip from start-up, per strategy.

``stickslip envelope [--strategies ...] [--wob-range MIN:MAX:N] [--rpm-range MIN:MAX:N] [--out DIR] [--json]``.

Each grid point is a start-up from rest (100 s by default) on the one-way coupled plant (``--coupling``
changes it; ``none`` keeps the torsion only) with the strategy's controller tuned once at the design
point (the paper's severe case, 220 kN at 12.57 rad/s, as a rig tunes its loop once); a point is free
by the verdict of :func:`toolbox.metrics.verdict` over the last 30 s: no stick-slip (SSI < 0.2), no
backward whirl and no sustained contact (contact fraction < 0.05), the bit within 10 % of its set point.
The cases run through the sweep engine (parallel, resumable); the result is an xarray dataset
``envelope.nc`` (dims ``strategy``, ``wob``, ``rpm``), ``envelope.json`` (``free_share`` per strategy, and
apart from it ``stick_slip_free_share`` and ``whirl_free_share``, ``best_baseline`` and each other strategy's
``lead_over_best_baseline`` (:func:`baseline_lead`), the SSI, contact and whirl grids) and
one map per strategy (``envelope_<strategy>.png``: the SSI, and the stick-slip and whirl regions apart).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np

from toolbox.plausibility import check_plausible
from toolbox.serialization import jsonable

from toolbox.metrics import FREE_CONTACT_FRACTION, FREE_SSI
from .scenarios import Scenario, Strategy, case_for
from .sweep import SweepCase, case_key, run_sweep

__all__ = ["envelope_case", "run_envelope", "parse_range", "baseline_lead", "DEFAULT_WOB_RANGE", "DEFAULT_RPM_RANGE"]

RPM = math.pi / 30.0
DEFAULT_WOB_RANGE = (50e3, 300e3, 6)     # N: 50, 100, ..., 300 kN
DEFAULT_RPM_RANGE = (40.0, 180.0, 8)     # rpm: 40, 60, ..., 180
DESIGN_WOB, DESIGN_SPEED = 220e3, 12.57  # N, rad/s: the point every controller is tuned at (the paper's severe case)


def parse_range(text: str, name: str, unit: str, lo_limit: float, hi_limit: float) -> tuple[float, float, int]:
    """``"MIN:MAX:N"`` -> (min, max, n), checked against the physical range [lo_limit, hi_limit] of the unit."""
    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise ValueError(f"--{name} {text!r}: expected MIN:MAX:N ({unit}), e.g. "
                         f"{'50e3:300e3:6' if unit == 'N' else '40:180:8'}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or n < 1 or (n > 1 and hi <= lo) or lo < 0:
        raise ValueError(f"--{name} {text!r}: need 0 <= MIN < MAX and N >= 1")
    if unit == "N" and hi < 1000:
        raise ValueError(f"--{name} {text!r}: a WOB below 1 kN; the flag is in newtons (did you mean kN x 1e3, "
                         f"e.g. {lo:g}e3:{hi:g}e3:{n}?)")
    if lo < lo_limit or hi > hi_limit:
        raise ValueError(f"--{name} {text!r}: outside [{lo_limit:g}, {hi_limit:g}] {unit}")
    for end in (lo, hi):   # the same plausibility as every other entry (toolbox.plausibility)
        check_plausible("wob" if unit == "N" else "rpm", end, f"--{name} {text!r}: an end at ")
    if n > 400:
        raise ValueError(f"--{name} {text!r}: at most 400 points per axis")
    return lo, hi, n


def envelope_case(payload: tuple) -> dict:
    """One grid point: start-up (from rest, or off bottom), SSI over the last 30 % of the time on bottom; the
    controller tuned at the design point (220 kN, 12.57 rad/s) of the same plant (the scenario's ``parameters``).

    ``payload`` is ``(scenario, strategy)`` or ``(scenario, strategy, draw)``: the plant a draw of the uncertain
    truth (:mod:`studies.draws`), the controller tuned at the nominal plant's design point all the same."""
    from toolbox.metrics import closed_loop_metrics

    from .closed_loop_study import run_case
    scenario, strategy, draw = payload if len(payload) == 3 else (*payload, None)
    # Tuned at the design point (220 kN, 12.57 rad/s) of the same plant: the user's parameters (--set, a
    # scenario's [parameters]) on seed 001's pendulum or on the field string's preset (never the string's own
    # elements: the design model is the pendulum).
    design = replace(scenario, wob=DESIGN_WOB, speed=DESIGN_SPEED).plant_parameters()
    case = case_for(scenario, strategy, design_params=design)
    if draw is not None:
        from .draws import with_draw
        case = with_draw(case, draw)
    outcome = run_case(case)
    r = outcome.result
    k = closed_loop_metrics(r, window_start=r.time[-1] - 0.3 * scenario.duration, setpoint=outcome.setpoint)
    return {"status": outcome.result.status, "message": outcome.result.message,
            **{key: k[key] for key in POINT_KEYS}, "wall_time_s": outcome.summary["wall_time_s"],
            "safe_rpm": outcome.summary.get("safe_rpm"), **({} if draw is None else {"draw": draw.as_dict()})}


#: What each grid point keeps (closed_loop_metrics' keys).
POINT_KEYS = ("ssi", "stick_fraction_creep", "mean_bit_speed", "bit_speed_error", "peak_motor_torque_run",
              "motor_torque_limited_samples", "fallback_steps", "startup_end_s", "wall_contact_time_run_s",
              "motor_torque_rate_limited_samples",
              "peak_surface_torque_run", "time_to_quench_s", "contact_fraction", "whirl_frequency_hz",
              "backward_whirl", "max_radial_displacement", "impacts_per_minute", "speed_setpoint_rpm", "free",
              "verdict", "verdict_reasons")


def _reason(res: dict) -> str:
    """Why a grid point is not free, from its measured KPIs."""
    if res.get("status") == "failed":
        return f"the run failed: {res.get('error', '')}"
    parts = []
    if res.get("status") == "partial":
        parts.append(f"the plant's integrator failed ({res.get('message', '')[:80]})")
    ssi = res.get("ssi")
    if ssi is None or not ssi < FREE_SSI:
        parts.append("the bit does not turn" if ssi is None else f"stick-slip remains (SSI {ssi:.3g}, creep share "
                     f"{res.get('stick_fraction_creep') or 0:.2f})")
    parts += [r for r in res.get("verdict_reasons") or [] if not r.startswith(("stick-slip", "the run did not"))]
    if res.get("motor_torque_limited_samples"):
        parts.append(f"motor-torque limit at {res['motor_torque_limited_samples']} samples")
    if res.get("fallback_steps"):
        parts.append(f"{res['fallback_steps']} controller steps fell back")
    if res.get("motor_torque_rate_limited_samples"):
        parts.append(f"torque-rate limit at {res['motor_torque_rate_limited_samples']} samples")
    return "; ".join(parts)


def run_envelope(strategies: Sequence[Strategy], out_dir: str | Path, *, wob_range=DEFAULT_WOB_RANGE,
                 rpm_range=DEFAULT_RPM_RANGE, coupling: str = "one-way", duration: float = 100.0, start: str = "rest",
                 workers: int | None = None, scheduler: str | None = None, progress: bool = True,
                 resume: bool = True, figures: bool = True, string: str | None = None, parameters: dict | None = None,
                 rig: dict | None = None, string_elements: int = 1, bit_rock: str = "tucker-wang",
                 band: float | None = None, draws: Sequence | None = None) -> dict:
    """Run the grid for every strategy and write the dataset, the JSON and the maps.

    ``string`` (a field string preset or TOML file) runs the grid on that field plant.  ``parameters`` and
    ``rig`` override the plant's parameters and the default rig by name (``--set``, ``--rig-set``, a
    scenario's tables); ``string_elements`` and ``bit_rock`` give the pendulum's structure.

    ``band`` [rpm]: the driller's permitted half-width around each point's target (``rpm_window = [r - band,
    r + band]``): the NMPC and the ``+window`` baselines choose their set point in it (issue 16).  The report's
    ``attainable`` grid marks the points where anything is free: a strategy at its point, or a fixed set point
    in the band that the speed windows of those strategies found free; ``free_share_of_attainable`` is each
    strategy's share of those (what no controller could do is not counted against one).

    ``draws`` (:class:`toolbox.uncertainty.TruthDraw` s): every point runs on each draw of the uncertain truth;
    the report's grids gain a last axis ``draw`` and :func:`_draw_summary` adds the share free over the points
    and draws with its Wilson interval, each point's count free and the spread of the share over the draws.
    """
    if band is not None and not (math.isfinite(band) and band > 0):
        raise ValueError(f"--band {band!r} rpm: must be finite and > 0")
    wobs = np.linspace(*wob_range[:2], wob_range[2])
    rpms = np.linspace(*rpm_range[:2], rpm_range[2])
    if start not in ("rest", "off-bottom"):
        raise ValueError(f"start = {start!r}: must be 'rest' or 'off-bottom'")
    base = Scenario(name="envelope", description=f"start-up from {start}", duration=duration, wob=DESIGN_WOB,
                    speed=DESIGN_SPEED, coupling=coupling, string_elements=string_elements, bit_rock=bit_rock,
                    parameters=dict(parameters or {}), rig=dict(rig or {}), start=start, string=string)
    plant_key = None if string is None else base.field_string().describe()
    cases = []
    # the user's plant enters the key (the default plant keeps the keys of the runs already done)
    plant = {"parameters": base.parameters, "rig": base.rig, "string_elements": string_elements,
             "bit_rock": bit_rock}
    user = () if plant == {"parameters": {}, "rig": {}, "string_elements": 1, "bit_rock": "tucker-wang"} else (plant,)
    from .draws import draw_key
    for g in strategies:
        for w in wobs:
            for r in rpms:
                s = replace(base, name=f"envelope-{w / 1e3:g}kN-{r:g}rpm", wob=float(w), speed=float(r) * RPM,
                            rpm_window=None if band is None else (max(float(r) - band, 1.0), float(r) + band))
                key_parts = ("env", g.name, f"{w / 1e3:g}kN", f"{r:g}rpm", coupling, duration, g.as_dict(), *user,
                             *([] if plant_key is None else [plant_key]), *([] if band is None else [f"band{band:g}"]))
                # (the start in the key: a case of the drive before issue 19 is not taken for one of today's)
                for d in draws or [None]:
                    labels = {"strategy": g.name, "wob": float(w), "rpm": float(r),
                              **({} if d is None else {"draw": d.index})}
                    cases.append(SweepCase(case_key(*key_parts, start, *draw_key(d)), labels,
                                           (s, g) if d is None else (s, g, d)))
    out = Path(out_dir)
    sweep = run_sweep(cases, envelope_case, out, workers=workers, scheduler=scheduler, progress=progress,
                      desc="envelope", resume=resume)
    if draws:
        per_draw = [_grids([c for c in cases if c.labels["draw"] == d.index], sweep.results, strategies, wobs, rpms)
                    for d in draws]
        grids = {key: np.stack([g[key] for g in per_draw], axis=-1) for key in per_draw[0]}
    else:
        grids = _grids(cases, sweep.results, strategies, wobs, rpms)
    ssi, status, free = grids["ssi"], grids["status"], grids["free"]
    names = [g.name for g in strategies]
    reasons: dict[str, list] = {n: [] for n in names}
    for c in cases:
        res = sweep.results[c.key]
        if not (res.get("free") and res.get("status") == "completed"):
            reasons[c.labels["strategy"]].append([c.labels["wob"], c.labels["rpm"], _reason(res)]
                                                 + ([c.labels["draw"]] if draws else []))
    report = {
        "free_ssi": FREE_SSI, "free_contact_fraction": FREE_CONTACT_FRACTION, "coupling": coupling,
        "duration_s": duration, "start": start, "not_free": reasons,
        "plant": "seed001" if string is None else base.field_string().name, "parameters": dict(base.parameters),
        "rig": dict(base.rig), "string_elements": string_elements, "bit_rock": bit_rock,
        "wob_N": wobs.tolist(), "rpm": rpms.tolist(), "strategies": names,
        "free_share": {n: float(np.mean(free[i])) for i, n in enumerate(names)},
        "stick_slip_free_share": {n: float(np.mean(ssi[i] < FREE_SSI)) for i, n in enumerate(names)},
        "whirl_free_share": {n: float(np.mean(~grids["whirl"][i] & np.isfinite(ssi[i]))) for i, n in enumerate(names)},
        "band_rpm": band,
        "attainable": grids["attainable"].tolist(),
        "attainable_share": float(np.mean(grids["attainable"])),
        "free_share_of_attainable": {n: (float(np.sum(free[i] & grids["attainable"]) / np.sum(grids["attainable"]))
                                         if grids["attainable"].any() else None) for i, n in enumerate(names)},
        **baseline_lead(strategies, {n: float(np.mean(free[i])) for i, n in enumerate(names)}),
        "ssi": {n: ssi[i].tolist() for i, n in enumerate(names)},
        "free": {n: free[i].tolist() for i, n in enumerate(names)},
        "contact_fraction": {n: grids["contact_fraction"][i].tolist() for i, n in enumerate(names)},
        "whirl_frequency_hz": {n: grids["whirl_frequency_hz"][i].tolist() for i, n in enumerate(names)},
        "verdict": {n: grids["verdict"][i].tolist() for i, n in enumerate(names)},
        "failed_points": {g.name: [[float(wobs[j]), float(rpms[k])] for j in range(len(wobs)) for k in range(len(rpms))
                                   if np.any(status[i, j, k] != "completed")] for i, g in enumerate(strategies)},
        "ran": sweep.ran, "skipped_done": sweep.skipped, "wall_time_s": sweep.wall_time_s,
    }
    if draws:
        report.update(_draw_summary(draws, names, free))
    out.mkdir(parents=True, exist_ok=True)
    (out / "envelope.json").write_text(json.dumps(jsonable(report), indent=2, allow_nan=False))
    import xarray as xr
    dims = ("strategy", "wob", "rpm") + (("draw",) if draws else ())
    ds = xr.Dataset({"ssi": (dims, ssi), "free": (dims, free.astype(np.int8)),
                     "contact_fraction": (dims, grids["contact_fraction"]),
                     "whirl_frequency_hz": (dims, grids["whirl_frequency_hz"]),
                     "whirl": (dims, grids["whirl"].astype(np.int8)),
                     "verdict": (dims, grids["verdict"].astype(str))},
                    coords={"strategy": names, "wob": wobs, "rpm": rpms,
                            **({"draw": [d.index for d in draws]} if draws else {})},
                    attrs={"title": "stickslip envelope: the verdict from start-up", "free_ssi": FREE_SSI,
                           "free_contact_fraction": FREE_CONTACT_FRACTION, "wob_units": "N", "rpm_units": "rev/min",
                           "coupling": coupling})
    if draws:
        from toolbox.uncertainty import FACTOR_NAMES
        for n in FACTOR_NAMES:
            ds[f"factor_{n}"] = (("draw",), np.array([d.factors[n] for d in draws]))
        ds.attrs["draw_seed"] = draws[0].seed
    ds.to_netcdf(out / "envelope.nc", engine="scipy")
    if figures and not draws:     # (with draws: the per-point counts are in envelope.json and envelope.nc)
        _maps(out, strategies, wobs, rpms, ssi, report["free_share"], grids)
    return report


def baseline_lead(strategies: Sequence[Strategy], shares: dict) -> dict:
    """The best baseline of the run and every other strategy's lead over it, in points of free share.

    A baseline is a strategy whose controller is one of the built-in baselines (stiff PI, SoftSpeed-like and
    Z-Torque-like in either tuning, oscillator-only, their ``+window`` forms); the lead of a
    strategy is its free share minus the best baseline's (issue 18: the NMPC's lead is measured against the best
    fairly tuned baseline, not against one of them).  ``best_baseline`` is ``None`` when the run holds none.
    """
    from .closed_loop_study import BASELINE_NAMES, WINDOW_BASELINES
    baselines = [g.name for g in strategies if g.controller in BASELINE_NAMES + WINDOW_BASELINES]
    if not baselines:
        return {"best_baseline": None, "best_baseline_free_share": None, "lead_over_best_baseline": {}}
    best = max(baselines, key=lambda n: shares[n])
    return {"best_baseline": best, "best_baseline_free_share": shares[best],
            "lead_over_best_baseline": {g.name: shares[g.name] - shares[best] for g in strategies
                                        if g.name not in baselines}}


def _draw_summary(draws, names, free) -> dict:
    """The envelope over draws: shares free over every (point, draw) with the Wilson interval, each point's count
    free of K, the spread over the draws of the grid's share free, and the draws themselves."""
    from toolbox.uncertainty import DEFAULT_RANGES

    from .draws import kpi_spread, share_free
    return {"draws": [d.as_dict() for d in draws], "uncertainty": DEFAULT_RANGES.rows(),
            "free_over_draws": {n: share_free(free[i].ravel()) for i, n in enumerate(names)},
            "free_count": {n: free[i].sum(axis=-1).astype(int).tolist() for i, n in enumerate(names)},
            "free_share_per_draw": {n: free[i].mean(axis=(0, 1)).tolist() for i, n in enumerate(names)},
            "free_share_spread": {n: kpi_spread(free[i].mean(axis=(0, 1))) for i, n in enumerate(names)}}


def _grids(cases, results, strategies, wobs, rpms) -> dict:
    """The per-point KPIs as (strategy, wob, rpm) arrays: SSI, contact, whirl, free, verdict, status.

    ``whirl`` marks the whirl region: backward whirl or sustained contact (the lateral criteria of the verdict).
    A failed point is NaN (not free, not counted in either region).
    """
    shape = (len(strategies), len(wobs), len(rpms))
    out = {key: np.full(shape, np.nan) for key in ("ssi", "contact_fraction", "whirl_frequency_hz")}
    out["status"] = np.empty(shape, dtype=object)
    out["verdict"] = np.full(shape, "failed", dtype=object)
    out["free"] = np.zeros(shape, bool)
    out["whirl"] = np.zeros(shape, bool)
    out["attainable"] = np.zeros(shape[1:], bool)
    names = [g.name for g in strategies]
    for c in cases:
        i = names.index(c.labels["strategy"])
        j = int(np.argmin(np.abs(wobs - c.labels["wob"])))
        k = int(np.argmin(np.abs(rpms - c.labels["rpm"])))
        res = results[c.key]
        out["status"][i, j, k] = res.get("status")
        if res.get("status") == "failed":
            continue
        for key in ("ssi", "contact_fraction", "whirl_frequency_hz"):
            v = res.get(key)
            out[key][i, j, k] = np.nan if v is None else v
        failing = res.get("verdict") or []
        out["verdict"][i, j, k] = ";".join(failing)
        out["free"][i, j, k] = bool(res.get("free"))
        out["whirl"][i, j, k] = bool({"backward whirl", "sustained contact"} & set(failing))
        out["attainable"][j, k] |= out["free"][i, j, k] or bool(res.get("safe_rpm"))
    return out


def _maps(out: Path, strategies, wobs, rpms, ssi, shares, grids) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    for i, g in enumerate(strategies):
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12.4, 4.6))
        im = ax.pcolormesh(rpms, wobs / 1e3, np.minimum(ssi[i], 1.5), cmap="RdYlGn_r", vmin=0, vmax=1.5,
                           shading="nearest")
        if len(wobs) > 1 and len(rpms) > 1 and np.isfinite(ssi[i]).any():
            cs = ax.contour(rpms, wobs / 1e3, np.nan_to_num(ssi[i], nan=2.0), levels=[FREE_SSI], colors="k",
                            linewidths=1.0)
            ax.clabel(cs, fmt={FREE_SSI: f"SSI {FREE_SSI}"}, fontsize=7)
        for j, w in enumerate(wobs):
            for k, r in enumerate(rpms):
                v = ssi[i, j, k]
                ax.text(r, w / 1e3, "x" if math.isnan(v) else f"{v:.2f}", ha="center", va="center", fontsize=6)
        ax.set_xlabel("top-drive speed target [rpm]")
        ax.set_ylabel("WOB [kN]")
        top = ax.secondary_xaxis("top", functions=(lambda r: r * RPM, lambda w: w / RPM))
        top.set_xlabel("[rad/s]")
        fig.colorbar(im, ax=ax, label=f"SSI from start-up (free below {FREE_SSI})")
        ax.set_title(f"{g.name}: SSI from start-up", fontsize=9)
        # regions: 0 free, 1 stick-slip only, 2 whirl (backward / contact) only, 3 both, 4 other (off set point,
        # failed run)
        stick = ssi[i] >= FREE_SSI
        whirl = grids["whirl"][i]
        region = np.where(grids["free"][i], 0, np.where(stick & whirl, 3, np.where(stick, 1, np.where(whirl, 2, 4))))
        colours = ListedColormap(["#4daf4a", "#e41a1c", "#377eb8", "#984ea3", "#bbbbbb"])
        ax2.pcolormesh(rpms, wobs / 1e3, region, cmap=colours, vmin=-0.5, vmax=4.5, shading="nearest")
        labels = ("free", "stick-slip", "whirl/contact", "both", "other")
        for j, w in enumerate(wobs):
            for k, r in enumerate(rpms):
                f = grids["whirl_frequency_hz"][i, j, k]
                text = labels[region[j, k]] + ("" if math.isnan(f) else f"\n{f:+.1f} Hz")
                ax2.text(r, w / 1e3, text, ha="center", va="center", fontsize=5)
        ax2.set_xlabel("top-drive speed target [rpm]")
        ax2.set_ylabel("WOB [kN]")
        ax2.set_title(f"{g.name}: {100 * shares[g.name]:.0f} % free (stick-slip and whirl regions apart)",
                      fontsize=9)
        fig.tight_layout()
        fig.savefig(out / f"envelope_{g.name}.png", dpi=110)
        plt.close(fig)
