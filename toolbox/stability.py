"""Stability maps over WOB x top-drive speed: linear (eigenvalues) beside simulated (SSI).

Two different questions, answered side by side on purpose:

* :func:`eigen_stability_map` -- is the steady drilling *equilibrium* linearly
  stable?  The spectral abscissa (largest real part) of the torsional poles at
  each (WOB, speed).  For the pendulum the boundary is the Hopf condition
  ``c_t + dT_bit/dphi'(Omega) = 0`` (:func:`hopf_wob`, analytic: the bit-rock
  laws are linear in the WOB, ``T = W b0 f(w)``, so ``W_crit = -c_t / (b0 f'(Omega))``).
* :func:`simulated_ssi_map` -- does the string stick-slip *from start-up*?
  The SSI ``(max - min) / (2 mean)`` of the bit speed over the last 30 % of a
  run from rest.

They differ: in the paper's severe cases (220 kN at 10.47 and 12.57 rad/s) the
equilibrium is stable and a large stick-slip limit cycle coexists with it
(subcritical: see :mod:`toolbox.describing_function`).  A linear margin does
not certify "no stick-slip".

Lateral poles are excluded from the spectral abscissa: about the centred
equilibrium (e = 0) the lateral block is undamped (quadratic drag) and
decoupled from the torsion (block-triangular A, checked), so its poles sit on
the imaginary axis for every operating point (see :mod:`toolbox.linearize`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .linearize import bit_torque_slope
from .model import ModelConfig, SymbolicModel
from .operating_point import OperatingPointError, find_equilibrium, model_for, solve_equilibrium
from .parameters import PlantParameters

__all__ = ["hopf_wob", "EigenMap", "eigen_stability_map", "SSIMap", "simulated_ssi_map",
           "plot_stability_maps", "LATERAL_STATES"]

LATERAL_STATES = ("x", "y", "vx", "vy")


def hopf_wob(params: PlantParameters, speeds: Sequence[float] | float, law: str = "tucker-wang") -> np.ndarray:
    """WOB [N] at which the pendulum's equilibrium loses stability (Hopf), per top-drive speed.

    ``c_t + W b0 f'(Omega) = 0``  ->  ``W_crit = -c_t / (b0 f'(Omega))``; ``inf`` where
    ``f'(Omega) >= 0`` (no velocity weakening: stable for every WOB).

    Parameters
    ----------
    params : PlantParameters
    speeds : float or array, shape (n,)
        Top-drive speeds [rad/s].

    Returns
    -------
    ndarray, shape (n,)
    """
    unit = params.replace(wob=1.0)
    speeds = np.atleast_1d(np.asarray(speeds, float))
    slope = np.array([bit_torque_slope(unit, w, law) for w in speeds])  # per newton of WOB [m s/rad]
    with np.errstate(divide="ignore"):
        return np.where(slope < 0, -params["torsional_damping"] / np.where(slope < 0, slope, -1.0), np.inf)


@dataclass(frozen=True)
class EigenMap:
    """Linear stability of the equilibrium on a WOB x speed grid.

    Attributes
    ----------
    wob : ndarray, shape (nw,)
        [N].
    speed : ndarray, shape (ns,)
        [rad/s].
    spectral_abscissa : ndarray, shape (nw, ns)
        Largest real part of the torsional poles [1/s] (``nan``: no equilibrium).
    frequency : ndarray, shape (nw, ns)
        |Im| of that pole [rad/s].
    hopf_wob : ndarray, shape (ns,)
        Analytic pendulum boundary [N] (:func:`hopf_wob`; exact for N = 1 with a speed source).
    config : dict
        Model structure.
    """

    wob: np.ndarray
    speed: np.ndarray
    spectral_abscissa: np.ndarray
    frequency: np.ndarray
    hopf_wob: np.ndarray
    config: dict = field(default_factory=dict)

    @property
    def stable(self) -> np.ndarray:
        """Equilibrium linearly stable, shape (nw, ns)."""
        return self.spectral_abscissa < 0

    def save(self, path: str | Path) -> Path:
        path = Path(path).with_suffix(".npz")
        np.savez(path, wob=self.wob, speed=self.speed, spectral_abscissa=self.spectral_abscissa,
                 frequency=self.frequency, hopf_wob=self.hopf_wob, config=json.dumps(self.config))
        return path


def eigen_stability_map(params: PlantParameters, wob: Sequence[float], speed: Sequence[float], *,
                        model: SymbolicModel | ModelConfig | None = None, flow: float | None = None) -> EigenMap:
    """Spectral abscissa of the equilibrium's torsional poles over ``wob`` x ``speed``.

    Parameters
    ----------
    params : PlantParameters
    wob, speed : sequence of float
        Grid [N], [rad/s].
    model : SymbolicModel or ModelConfig, optional
        Default: the torsion-only pendulum with a speed source.
    flow : float, optional
        Flow [m^3/s] for models with an oscillator.
    """
    model = model_for(model)
    wob = np.asarray(wob, float)
    speed = np.asarray(speed, float)
    base = params.replace(wob=float(wob.max()), **({"flow_rate": float(flow)} if flow is not None else {}))
    # one validated equilibrium (buckling, eccentricity handling), then the fast path
    eq0 = find_equilibrium(model, base)
    P = dict(eq0.params.as_dict())
    p = eq0.p.copy()
    names = model.parameter_names
    iw, isp = names.index("wob"), names.index("surface_speed")
    jac = model.jacobian_functions()
    tors = [i for i, n in enumerate(model.state_names) if n not in LATERAL_STATES and n not in eq0.cyclic_states]
    lat = [i for i, n in enumerate(model.state_names) if n in LATERAL_STATES]
    sa = np.full((wob.size, speed.size), np.nan)
    fq = np.full_like(sa, np.nan)
    for a, W in enumerate(wob):
        for b, w in enumerate(speed):
            P["wob"], P["surface_speed"] = float(W), float(w)
            p[iw], p[isp] = W, w
            try:
                x, u, _, _, _ = solve_equilibrium(model, P, p)
            except OperatingPointError:
                continue
            A = np.asarray(jac(x, u, p)[0], float)
            if lat and np.any(A[np.ix_(tors, lat)] != 0):
                ev = np.linalg.eigvals(A[np.ix_(tors + lat, tors + lat)])  # coupled: all poles
            else:
                ev = np.linalg.eigvals(A[np.ix_(tors, tors)])
            k = int(np.argmax(ev.real))
            sa[a, b], fq[a, b] = ev[k].real, abs(ev[k].imag)
    cfg = model.config
    return EigenMap(wob, speed, sa, fq, hopf_wob(params, speed, cfg.bit_rock),
                    {"coupling": cfg.coupling, "string_elements": cfg.string_elements, "top_drive": cfg.top_drive,
                     "bit_rock": cfg.bit_rock, "oscillator": cfg.oscillator, "flow": flow})


@dataclass(frozen=True)
class SSIMap:
    """Simulated stick-slip from start-up on a WOB x speed grid.

    Attributes
    ----------
    wob, speed : ndarray, shapes (nw,), (ns,)
        [N], [rad/s].
    ssi : ndarray, shape (nw, ns)
        ``(max - min) / (2 mean)`` of the bit speed over the last 30 % [-].
    stick_fraction : ndarray, shape (nw, ns)
        Fraction of the window with bit speed below ``creep_threshold`` [-].
    period : ndarray, shape (nw, ns)
        Stick-slip period [s] (``nan`` without stick-slip).
    max_bit_speed : ndarray, shape (nw, ns)
        [rad/s].
    duration, dt, creep_threshold : float
        Run length [s], output step [s], stick threshold [rad/s].
    wall_time : float
        Total simulation time [s].
    """

    wob: np.ndarray
    speed: np.ndarray
    ssi: np.ndarray
    stick_fraction: np.ndarray
    period: np.ndarray
    max_bit_speed: np.ndarray
    duration: float
    dt: float
    creep_threshold: float
    wall_time: float
    config: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        path = Path(path).with_suffix(".npz")
        np.savez(path, wob=self.wob, speed=self.speed, ssi=self.ssi, stick_fraction=self.stick_fraction,
                 period=self.period, max_bit_speed=self.max_bit_speed,
                 meta=json.dumps({"duration": self.duration, "dt": self.dt, "creep_threshold": self.creep_threshold,
                                  "config": self.config}))
        return path


def simulated_ssi_map(params: PlantParameters, wob: Sequence[float], speed: Sequence[float], *,
                      model: SymbolicModel | ModelConfig | None = None, duration: float = 60.0,
                      dt: float = 0.01, creep_threshold: float = 0.5, rtol: float = 1e-6) -> SSIMap:
    """SSI of runs from rest (the paper's start-up) on ``wob`` x ``speed``.

    Torsion-only runs cost ~0.05 s each at the defaults (60 s, 10 ms output, cvodes rtol 1e-6).
    """
    from .metrics import compute_metrics
    from .simulation import Simulator
    model = model_for(model)
    wob = np.asarray(wob, float)
    speed = np.asarray(speed, float)
    params.replace(wob=float(wob.max()))  # validates the largest WOB (buckling) once
    sim = Simulator(model, dt=dt, rtol=rtol, atol=1e-9 if not model.config.lateral else 1e-10)
    pvec = model.parameter_vector(params)
    names = model.parameter_names
    iw, isp = names.index("wob"), names.index("surface_speed")
    shape = (wob.size, speed.size)
    ssi, stick, period, wmax = (np.full(shape, np.nan) for _ in range(4))
    start = time.perf_counter()
    for a, W in enumerate(wob):
        for b, w in enumerate(speed):
            p = pvec.copy()
            p[iw], p[isp] = W, w
            u = model.default_input(dict(zip(names, p)))
            res = sim.run(p, duration, input_signal=u)
            m = compute_metrics(res, creep_threshold=creep_threshold)
            ssi[a, b] = np.nan if m.ssi is None else m.ssi
            stick[a, b] = m.stick_fraction_creep
            period[a, b] = np.nan if m.stick_slip_period is None else m.stick_slip_period
            wmax[a, b] = m.max_bit_speed
    cfg = model.config
    return SSIMap(wob, speed, ssi, stick, period, wmax, float(duration), float(dt), float(creep_threshold),
                  time.perf_counter() - start,
                  {"coupling": cfg.coupling, "string_elements": cfg.string_elements, "top_drive": cfg.top_drive})


def plot_stability_maps(eig: EigenMap, ssi: SSIMap | None, path: str | Path, *, ssi_level: float = 0.5):
    """Two panels: spectral abscissa with the analytic Hopf curve, and the simulated SSI.

    Both panels show the Hopf boundary (dashed) and the simulated SSI = ``ssi_level``
    contour, so the coexistence region (stable equilibrium, stick-slip from start-up)
    is visible.  Saved to ``path``; returns the figure.
    """
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm
    ncol = 2 if ssi is not None else 1
    fig, axes = plt.subplots(1, ncol, figsize=(6.2 * ncol, 4.8), squeeze=False)
    ax = axes[0, 0]
    sa = eig.spectral_abscissa
    lim = np.nanmax(np.abs(sa)) if np.any(np.isfinite(sa)) else 1.0
    mesh = ax.pcolormesh(eig.speed, eig.wob / 1e3, sa, shading="auto", cmap="RdBu_r",
                         norm=TwoSlopeNorm(0.0, -lim, lim))
    fig.colorbar(mesh, ax=ax, label="largest Re(pole) [1/s]")
    if sa.shape[0] > 1 and sa.shape[1] > 1 and np.nanmin(sa) < 0 < np.nanmax(sa):
        ax.contour(eig.speed, eig.wob / 1e3, sa, levels=[0.0], colors="k", linewidths=1.2)
    hw = np.where(np.isfinite(eig.hopf_wob), eig.hopf_wob / 1e3, np.nan)
    ax.plot(eig.speed, hw, "k--")
    ax.set_ylim(eig.wob.min() / 1e3, eig.wob.max() / 1e3)
    ax.set_xlabel("top-drive speed [rad/s]")
    ax.set_ylabel("WOB [kN]")
    ax.set_title("equilibrium: eigenvalue stability", fontsize=10)
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color="k", ls="--", label="Hopf: c_t + dT_bit/dphi' = 0 (left of it: unstable equilibrium)")]
    if ssi is not None:
        ax2 = axes[0, 1]
        mesh2 = ax2.pcolormesh(ssi.speed, ssi.wob / 1e3, ssi.ssi, shading="auto", cmap="viridis", vmin=0)
        fig.colorbar(mesh2, ax=ax2, label="SSI (max-min)/(2 mean) [-]")
        if ssi.ssi.shape[0] > 1 and ssi.ssi.shape[1] > 1 and np.nanmin(ssi.ssi) < ssi_level < np.nanmax(ssi.ssi):
            for a_ in (ax, ax2):
                cs = a_.contour(ssi.speed, ssi.wob / 1e3, ssi.ssi, levels=[ssi_level], colors="w" if a_ is ax2 else "m",
                                linewidths=1.5, linestyles=":")
                a_.clabel(cs, fmt=f"SSI {ssi_level:g}", fontsize=8, inline=True)
            handles.append(Line2D([], [], color="m", ls=":", lw=1.5,
                                  label=f"simulated SSI = {ssi_level:g} (left of it: stick-slip from rest)"))
        ax2.plot(eig.speed, hw, "w--")
        ax2.set_ylim(ssi.wob.min() / 1e3, ssi.wob.max() / 1e3)
        ax2.set_xlim(ssi.speed.min(), ssi.speed.max())
        ax2.set_xlabel("top-drive speed [rad/s]")
        ax2.set_ylabel("WOB [kN]")
        ax2.set_title(f"simulated from rest ({ssi.duration:g} s); dotted: SSI = {ssi_level:g}, dashed: Hopf",
                      fontsize=10)
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.9)
    for a_ in axes.flat:  # rpm beside rad/s
        top = a_.secondary_xaxis("top", functions=(lambda w: w * 30 / np.pi, lambda n: n * np.pi / 30))
        top.set_xlabel("[rpm]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig
