"""Describing-function (harmonic-balance) estimate of the pendulum's stick-slip limit cycle.

The torsional pendulum with an ideal speed source (Eq. 1, third line, T_lat = 0),
written for the bit-speed deviation ``v = phi' - Omega``::

    I_m v'' + c_t v' + k_t v = -d/dt [T_bit(Omega + v)]

Assume ``v = a sin(omega t)``.  The bit-rock law is a memoryless function of
speed, so its first harmonic is in phase with ``v``: it acts as an *equivalent
damping* ::

    N(a) = 1/(pi a) * integral_0^{2 pi} T_bit(Omega + a sin th) sin th d th    [N m s/rad]

(the mean part only shifts the twist).  Harmonic balance then gives

    omega^2 = k_t / I_m          and          c_t + N(a) = 0.

``N(0) = dT_bit/dphi'(Omega)``: the linear (Hopf) condition is recovered at
``a -> 0``.  For the Tucker-Wang law ``N(a)`` first falls as the swing reaches
the steep velocity-weakening region near zero speed (a root with ``dN/da < 0``:
an *unstable* cycle, the separatrix between the stable equilibrium and
stick-slip), then rises steeply once the swing reaches negative speeds, where
the tanh acts as a 55 kN m s/rad damper (a root with ``dN/da > 0``: the
*stable* stick-slip cycle, amplitude just above Omega).

Limits of the estimate: the real cycle is not sinusoidal.  The bit creeps
(0.1-0.2 rad/s) while the string winds up and then slips to ~2.2 Omega; the
sinusoid instead dips to ``Omega - a < 0``.  The harmonic-balance period is the
natural period ``2 pi sqrt(I_m/k_t)`` (7.56 s for seed 001), shorter than the
simulated 8.2 s because the stick phase lengthens the cycle.  The estimate of
the peak-to-peak half-amplitude (``a`` against ``(max - min)/2``) is good; see
``docs/linear-design.md`` for the numbers and :func:`compare_with_simulation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .bitrock import bit_rock_torque
from .parameters import PlantParameters

__all__ = ["equivalent_damping", "LimitCycleEstimate", "estimate_limit_cycle", "SimulatedCycle",
           "simulated_limit_cycle", "compare_with_simulation"]


def equivalent_damping(params: PlantParameters, amplitude, speed: float | None = None,
                       law: str = "tucker-wang", n_quad: int = 4096) -> np.ndarray:
    """Describing function ``N(a)`` of the bit-rock law about ``Omega`` [N m s/rad].

    Parameters
    ----------
    params : PlantParameters
    amplitude : float or ndarray, shape (m,)
        Bit-speed amplitudes ``a`` [rad/s], > 0.
    speed : float, optional
        Mean bit speed Omega [rad/s]; default ``surface_speed``.
    n_quad : int
        Points of the periodic trapezoidal rule over one cycle (spectrally accurate for
        smooth laws; 4096 resolves the 0.5 rad/s tanh layer for a < 100 rad/s).

    Returns
    -------
    ndarray, shape (m,)
    """
    P = params.as_dict()
    omega = P["surface_speed"] if speed is None else float(speed)
    a = np.atleast_1d(np.asarray(amplitude, float))
    if np.any(a <= 0):
        raise ValueError("amplitude must be > 0 rad/s")
    th = 2 * np.pi * np.arange(n_quad) / n_quad
    s = np.sin(th)
    T = bit_rock_torque(law, omega + a[:, None] * s[None, :], P)
    return (2.0 / a) * np.mean(T * s[None, :], axis=1)


@dataclass(frozen=True)
class LimitCycleEstimate:
    """Harmonic-balance result for the pendulum.

    Attributes
    ----------
    amplitude : float or None
        Bit-speed amplitude of the stable cycle [rad/s] (``None``: no stable cycle).
    unstable_amplitude : float or None
        Amplitude of the unstable cycle (separatrix) [rad/s], if any.
    frequency : float
        ``sqrt(k_t / I_m)`` [rad/s].
    period : float
        ``2 pi / frequency`` [s].
    mean_speed : float
        Omega [rad/s].
    ssi : float or None
        ``amplitude / Omega``: the SSI a sinusoid of that amplitude has [-].
    amplitudes, damping : ndarray, shape (m,)
        The scanned ``a`` [rad/s] and ``N(a)`` [N m s/rad] (for plots).
    torsional_damping : float
        c_t [N m s/rad].
    """

    amplitude: float | None
    unstable_amplitude: float | None
    frequency: float
    period: float
    mean_speed: float
    ssi: float | None
    amplitudes: np.ndarray
    damping: np.ndarray
    torsional_damping: float


def estimate_limit_cycle(params: PlantParameters, speed: float | None = None, law: str = "tucker-wang",
                         max_ratio: float = 4.0, n_scan: int = 2000) -> LimitCycleEstimate:
    """Solve ``c_t + N(a) = 0`` for the pendulum (roots bracketed on a scan, refined by bisection)."""
    from scipy.optimize import brentq
    P = params.as_dict()
    omega = P["surface_speed"] if speed is None else float(speed)
    if omega <= 0:
        raise ValueError(f"speed = {omega} rad/s: the describing function needs a positive mean speed")
    c_t = P["torsional_damping"]
    a = np.linspace(1e-3 * omega, max_ratio * omega, n_scan)
    g = c_t + equivalent_damping(params, a, omega, law)
    roots = []
    for i in np.flatnonzero(np.sign(g[:-1]) * np.sign(g[1:]) < 0):
        r = brentq(lambda x: c_t + float(equivalent_damping(params, x, omega, law)[0]), a[i], a[i + 1],
                   xtol=1e-10 * omega)
        roots.append((r, g[i + 1] > g[i]))  # rising c_t + N(a): stable
    stable = [r for r, up in roots if up]
    unstable = [r for r, up in roots if not up]
    amp = max(stable) if stable else None
    w = math.sqrt(P["torsional_stiffness"] / P["string_inertia"])
    return LimitCycleEstimate(amp, min(unstable) if unstable else None, w, 2 * math.pi / w, omega,
                              None if amp is None else amp / omega, a, g - c_t, c_t)


@dataclass(frozen=True)
class SimulatedCycle:
    """Stick-slip cycle measured on the nonlinear pendulum (last 30 % of a run from rest).

    Attributes
    ----------
    half_amplitude : float
        ``(max - min)/2`` of the bit speed [rad/s].
    period : float or None
        Stick-slip period [s] (mean-level crossings, :func:`toolbox.metrics.stick_slip_period`).
    ssi, min_speed, max_speed, mean_speed : float
    """

    half_amplitude: float
    period: float | None
    ssi: float | None
    min_speed: float
    max_speed: float
    mean_speed: float


def simulated_limit_cycle(params: PlantParameters, duration: float = 100.0, dt: float = 1e-2) -> SimulatedCycle:
    """Run the torsion-only pendulum from rest and measure its cycle."""
    from .metrics import compute_metrics
    from .operating_point import model_for
    from .simulation import Simulator
    model = model_for()
    res = Simulator(model, dt=dt, rtol=1e-8, atol=1e-10).run(params, duration)
    m = compute_metrics(res)
    return SimulatedCycle(0.5 * (m.max_bit_speed - m.min_bit_speed), m.stick_slip_period, m.ssi,
                          m.min_bit_speed, m.max_bit_speed, m.mean_bit_speed)


def compare_with_simulation(params: PlantParameters, duration: float = 100.0) -> dict:
    """Describing-function estimate beside the simulated cycle (relative errors)."""
    est = estimate_limit_cycle(params)
    sim = simulated_limit_cycle(params, duration)
    out = {"df_amplitude": est.amplitude, "df_unstable_amplitude": est.unstable_amplitude,
           "df_period": est.period, "df_ssi": est.ssi,
           "sim_half_amplitude": sim.half_amplitude, "sim_period": sim.period, "sim_ssi": sim.ssi,
           "sim_min_speed": sim.min_speed, "sim_max_speed": sim.max_speed}
    out["sim_stick_slip"] = bool(sim.ssi is not None and sim.ssi > 0.5)
    if est.amplitude is not None and out["sim_stick_slip"]:
        out["amplitude_error"] = est.amplitude / sim.half_amplitude - 1
    if sim.period and out["sim_stick_slip"]:
        out["period_error"] = est.period / sim.period - 1
    return out
