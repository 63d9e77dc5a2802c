"""The figure of one run: what a driller reads first, for a simulation or a closed-loop result.

:func:`plot_result` draws a :class:`~toolbox.simulation.SimulationResult` or a
:class:`~toolbox.closed_loop.ClosedLoopResult` (saved ones load with their ``load``; ``stickslip plot``
does both):

* bit speed and surface (top-drive) speed [rad/s, rpm on the right axis], with the driller's target
  for a closed-loop run;
* surface torque (and bit torque) [kN m];
* when the run has lateral states: the BHA orbit over the metrics window with the clearance circle
  drawn on top, and the whirl spectrogram with its colour bar.

The metrics window (the last 30 %) is shaded and the title carries the operating point and the
headline metrics.  ``signals=[...]`` replaces the time panels by one panel per named signal.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["plot_result", "signal_unit"]

_RPM = 30.0 / math.pi
#: display scale and unit for an SI unit
_DISPLAY = {"N m": (1e-3, "kN m"), "m": (1e3, "mm"), "m^3/s": (1e3, "L/s"), "Pa": (1e-6, "MPa"), "N": (1e-3, "kN")}


def _plant(result):
    """The SimulationResult of ``result`` (itself, or a closed-loop result's plant)."""
    return getattr(result, "plant", result)


def signal_unit(result, name: str) -> str:
    """SI unit of a signal of a SimulationResult or ClosedLoopResult ("" if unknown)."""
    plant = _plant(result)
    group, _, key = name.partition(".")
    if key and plant is not result:
        from .closed_loop import MEASUREMENT_NAMES, MEASUREMENT_UNITS
        actuator_units = {"speed_reference": "rad/s", "motor_torque": "N m", "flow": "m^3/s"}
        if group == "measured" and key in MEASUREMENT_NAMES:
            return MEASUREMENT_UNITS[MEASUREMENT_NAMES.index(key)]
        if group in ("requested", "applied"):
            return actuator_units.get(key, "")
        if group == "limit":
            return "-"
        if group == "downhole":
            return "s" if key.endswith("_time") else "rad/s"
        name = key
    if name == "setpoint":
        return "rad/s"
    if name == "standpipe_pressure":
        return "Pa"
    for names, units in ((plant.output_names, plant.output_units), (plant.state_names, plant.state_units),
                         (plant.input_names, plant.input_units)):
        if name in names:
            return units[names.index(name)]
    return ""


def _rpm_axis(ax) -> None:
    rpm = ax.secondary_yaxis("right", functions=(lambda w: w * _RPM, lambda n: n / _RPM))
    rpm.set_ylabel("[rpm]")


def _title(result, window_start: float) -> str:
    plant = _plant(result)
    P, model = plant.parameters, plant.model
    parts = [str(model.get("name", "run"))]
    if "wob" in P:
        parts.append(f"WOB {P['wob'] / 1e3:g} kN")
    if "surface_speed" in P:
        parts.append(f"target {P['surface_speed']:.4g} rad/s ({P['surface_speed'] * _RPM:.4g} rpm)")
    if model.get("coupling"):
        parts.append(f"coupling {model['coupling']}")
    if P.get("flow_rate"):
        parts.append(f"flow {P['flow_rate'] * 1e3:.3g} L/s")
    if plant is not result:
        est = getattr(result, "estimator", "none")
        parts.insert(0, f"{getattr(result, 'controller', '')}" + ("" if est == "none" else f" + {est}"))
    line2 = ""
    try:
        from .metrics import compute_metrics
        m = compute_metrics(plant, window_start=window_start)
        ssi = "-" if m.ssi is None else f"{m.ssi:.3g}"
        line2 = (f"SSI {ssi}, time below {m.creep_threshold:g} rad/s (creep) {100 * m.stick_fraction_creep:.1f} %, "
                 f"mean bit speed {m.mean_bit_speed:.4g} rad/s ({m.mean_bit_speed * _RPM:.4g} rpm), "
                 f"over t >= {window_start:.4g} s (shaded)")
    except ValueError:
        pass
    return ", ".join(parts) + ("\n" + line2 if line2 else "")


def plot_result(result, path: str | Path | None = None, *, signals: Sequence[str] | None = None,
                title: str | None = None, window_start: float | None = None):
    """Figure of one run (see the module notes); saved to ``path`` if given.

    Parameters
    ----------
    result : SimulationResult or ClosedLoopResult
    path : str or Path, optional
        PNG (or any matplotlib format) to write; directories are created.
    signals : sequence of str, optional
        Signals to draw instead of the default time panels, one panel each (any name ``result[name]``
        accepts, e.g. ``bit_torque``, ``contact_force``, ``measured.surface_torque``).
    title : str, optional
        Replaces the default title (operating point and headline metrics).
    window_start : float, optional
        Start of the shaded metrics window [s]; default the last 30 % of the run.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    KeyError
        An unknown signal name (the message lists the known ones).
    """
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    plant = _plant(result)
    t = np.asarray(result.time, float)
    t0, t1 = float(t[0]), float(t[-1])
    w0 = t1 - 0.3 * (t1 - t0) if window_start is None else float(window_start)
    signals = list(signals) if signals else None
    if signals:
        for name in signals:
            result[name]  # raises KeyError with the known names
    lateral = plant.has("x") and plant.has("y")
    n_time = len(signals) if signals else 2
    fig = plt.figure(figsize=(11, 2.3 * n_time + (4.6 if lateral else 0.0) + 1.0), layout="constrained")
    if lateral:
        top, bottom = fig.add_gridspec(2, 1, height_ratios=[1.15 * n_time, 2.0])
        time_grid = top.subgridspec(n_time, 1)
    else:
        time_grid = fig.add_gridspec(n_time, 1)
    axes = []
    for i in range(n_time):
        axes.append(fig.add_subplot(time_grid[i, 0], sharex=axes[0] if axes else None))

    if signals:
        for ax, name in zip(axes, signals):
            unit = signal_unit(result, name)
            scale, shown = _DISPLAY.get(unit, (1.0, unit))
            ax.plot(t, np.asarray(result[name], float) * scale, lw=0.9, color="C0")
            ax.set_ylabel(f"{name}\n[{shown}]" if shown else name, fontsize=9)
            if unit == "rad/s":
                _rpm_axis(ax)
    else:
        ax = axes[0]
        ax.plot(t, result["bit_speed"], color="C3", lw=1.0, label="bit speed")
        if plant.has("top_drive_speed"):
            ax.plot(t, result["top_drive_speed"], color="C0", lw=1.0, label="surface (top-drive) speed")
        if hasattr(result, "setpoint"):
            ax.plot(t, result.setpoint, "k--", lw=0.8, label="target")
        ax.set_ylabel("speed [rad/s]")
        _rpm_axis(ax)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
        ax = axes[1]
        if plant.has("surface_torque"):
            ax.plot(t, np.asarray(result["surface_torque"]) / 1e3, color="C0", lw=1.0, label="surface torque")
        if plant.has("bit_torque"):
            ax.plot(t, np.asarray(result["bit_torque"]) / 1e3, color="C3", lw=0.7, alpha=0.7, label="bit torque")
        if plant is not result:
            ax.plot(t, np.asarray(result["applied.motor_torque"]) / 1e3, color="C1", lw=0.7, alpha=0.8,
                    label="motor torque (applied)")
        ax.set_ylabel("torque [kN m]")
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    for ax in axes:
        ax.axvspan(max(w0, t0), t1, color="0.92", zorder=0)
        ax.grid(True, alpha=0.35)
        ax.set_xlim(t0, t1)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("time [s]")

    if lateral:
        lower = bottom.subgridspec(1, 2)
        _orbit(fig.add_subplot(lower[0, 0]), plant, w0)
        _spectrogram(fig, fig.add_subplot(lower[0, 1]), plant)
    fig.suptitle(title or _title(result, w0), fontsize=9.5)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def _orbit(ax, plant, w0: float) -> None:
    """BHA orbit over the window, the clearance circle on top."""
    w = plant.window(w0)
    ax.plot(1e3 * w["x"], 1e3 * w["y"], color="C1", lw=0.4, label=f"orbit, t >= {w0:.4g} s")
    r_c = plant.parameters.get("radial_clearance")
    lim = 1e3 * float(np.max(np.hypot(w["x"], w["y"]))) * 1.15
    if r_c:
        a = np.linspace(0, 2 * np.pi, 400)
        ax.plot(1e3 * r_c * np.cos(a), 1e3 * r_c * np.sin(a), color="k", ls=(0, (4, 4)), lw=0.8, zorder=5,
                label=f"clearance {1e3 * r_c:.1f} mm")
        lim = max(lim, 1.15e3 * r_c)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title("BHA orbit", fontsize=9)
    ax.legend(loc="upper right", fontsize=7)


def _spectrogram(fig, ax, plant) -> None:
    """Whirl spectrogram (negative frequency = backward whirl) with its colour bar."""
    from .metrics import whirl_spectrogram
    n = min(2048, len(plant.time))
    try:
        f, tt, S = whirl_spectrogram(plant, nperseg=n)
    except ValueError:
        ax.text(0.5, 0.5, "run too short for a spectrogram", ha="center", va="center", transform=ax.transAxes)
        return
    band = np.abs(f) <= 15.0
    level = 10 * np.log10(S[band] + 1e-30)
    mesh = ax.pcolormesh(tt, f[band], level, shading="auto", cmap="viridis", vmin=level.max() - 60, vmax=level.max())
    fig.colorbar(mesh, ax=ax, label="PSD of x + i y [dB re 1 m^2/Hz]")
    ax.set_ylim(-15, 15)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("whirl frequency [Hz]\n(< 0: backward)")
    ax.set_title("whirl spectrogram", fontsize=9)
