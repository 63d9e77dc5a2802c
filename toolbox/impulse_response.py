"""Torsional response of a drill-string segment to the oscillator's impulse train (seed 000).

The segment is the single-degree-of-freedom model of Eq. 38-40,
``J_d theta'' + C_d theta' + K_d theta = T(t)``, with ``J_d`` and ``K_d`` from Eq. 39
(hollow cylinder of length l). For an impulse train ``T = sum_k H_k delta(t - t_k)`` the response
from rest is the superposition over *all* past impacts (Eq. 34-37 and 41-43, corrected: each
impact adds its own term from its own instant on, with its own sign)::

    theta(t) = sum_{t_k < t} H_k / (J w_d) exp(-zeta w_n (t - t_k)) sin(w_d (t - t_k))

A CasADi (CVODES) simulation of the same segment driven by half-sine pulses of finite width w and
the same impulses converges to it as w -> 0: O(w) when the pulse starts at the impact instant
(its centroid lags by w/2), O(w^2) when it is centred on it (see ``convergence_study``).

SI units throughout: s, rad, rad/s, N m, N m s, kg m^2, N m/rad, N m s/rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .oscillator import ImpactTrain

__all__ = [
    "StringSegment",
    "seed000_segment",
    "SegmentResponse",
    "impulse_response",
    "train_response",
    "simulate_pulse_train",
    "ConvergenceResult",
    "convergence_study",
]


def _positive(name: str, value: float, allow_zero: bool = False) -> None:
    v = float(value)
    ok = math.isfinite(v) and (v >= 0.0 if allow_zero else v > 0.0)
    if not ok:
        raise ValueError(f"{name}={value!r} must be finite and {'>= 0' if allow_zero else '> 0'}")


@dataclass(frozen=True)
class StringSegment:
    """Lumped torsional segment of Eq. 38: J_d theta'' + C_d theta' + K_d theta = T.

    Attributes
    ----------
    inertia : J_d [kg m^2].  stiffness : K_d [N m/rad].  damping : C_d [N m s/rad], default 0
        (Eq. 40); must stay under-damped (zeta < 1).
    """

    inertia: float = field(metadata={"unit": "kg m^2", "source": "Eq. 39", "description": "rotational inertia J_d"})
    stiffness: float = field(metadata={"unit": "N m/rad", "source": "Eq. 39", "description": "torsional stiffness K_d"})
    damping: float = field(default=0.0, metadata={"unit": "N m s/rad", "source": "Eq. 38 (0 in Eq. 40)",
                                                  "description": "viscous damping C_d"})

    def __post_init__(self) -> None:
        _positive("inertia", self.inertia)
        _positive("stiffness", self.stiffness)
        _positive("damping", self.damping, allow_zero=True)
        if self.damping_ratio >= 1.0:
            raise ValueError(f"damping={self.damping!r} gives damping ratio {self.damping_ratio:.3g} >= 1; "
                             "only under-damped segments are supported")

    @property
    def natural_frequency(self) -> float:
        """w_n = sqrt(K_d / J_d) [rad/s]."""
        return math.sqrt(self.stiffness / self.inertia)

    @property
    def damping_ratio(self) -> float:
        """zeta = C_d / (2 sqrt(K_d J_d)) [-]."""
        return self.damping / (2.0 * math.sqrt(self.stiffness * self.inertia))

    @property
    def damped_frequency(self) -> float:
        """w_d = w_n sqrt(1 - zeta^2) [rad/s]."""
        return self.natural_frequency * math.sqrt(1.0 - self.damping_ratio ** 2)

    @classmethod
    def from_pipe(cls, outer_diameter: float, inner_diameter: float, length: float,
                  density: float = 7850.0, shear_modulus: float = 80.0e9,
                  damping_ratio: float = 0.0, mass: float | None = None) -> "StringSegment":
        """Segment from Eq. 39.

        ``J_d = m_d ((D/2)^2 + (d/2)^2) / 2`` and ``K_d = pi G D^4 (1 - (d/D)^4) / (32 l)``, with
        ``m_d = rho pi (D^2 - d^2) l / 4`` unless ``mass`` [kg] is given; ``damping_ratio`` sets
        ``C_d = 2 zeta sqrt(K_d J_d)``. Diameters and length in m, density kg/m^3, G in Pa.
        """
        for name, v in (("outer_diameter", outer_diameter), ("inner_diameter", inner_diameter),
                        ("length", length), ("density", density), ("shear_modulus", shear_modulus)):
            _positive(name, v)
        if not inner_diameter < outer_diameter:
            raise ValueError(f"inner_diameter={inner_diameter!r} must be < outer_diameter={outer_diameter!r}")
        _positive("damping_ratio", damping_ratio, allow_zero=True)
        m = density * math.pi * (outer_diameter ** 2 - inner_diameter ** 2) * length / 4.0 if mass is None else mass
        _positive("mass", m)
        j = 0.5 * m * ((outer_diameter / 2.0) ** 2 + (inner_diameter / 2.0) ** 2)
        k = math.pi * shear_modulus * outer_diameter ** 4 / (32.0 * length) * (1.0 - (inner_diameter / outer_diameter) ** 4)
        return cls(inertia=j, stiffness=k, damping=2.0 * damping_ratio * math.sqrt(k * j))


def seed000_segment(damping_ratio: float = 0.0) -> StringSegment:
    """Default segment for the seed-000 reproduction (the paper gives no J_d, K_d values).

    Assumption: 1 m of 127 mm OD steel (the tool body around r3 = 58.5 mm) with a 57 mm bore
    (D2), rho = 7850 kg/m^3, G = 80 GPa: J_d = 0.192 kg m^2, K_d = 1.96e6 N m/rad, 508 Hz.
    It gives vibration angles of a few 1e-4 rad at 30 L/s, the order of the paper's
    "4x10^4" (read as 4e-4 rad).
    """
    return StringSegment.from_pipe(0.127, 0.057, 1.0, damping_ratio=damping_ratio)


@dataclass(frozen=True)
class SegmentResponse:
    """Segment motion on a time grid. time [s], angle [rad], angular_velocity [rad/s], shape (n,);
    impulse_times [s] and impulses [N m s], shape (m,), the train that drove it."""

    time: np.ndarray
    angle: np.ndarray
    angular_velocity: np.ndarray
    impulse_times: np.ndarray
    impulses: np.ndarray


def impulse_response(segment: StringSegment, impulse_times: Sequence[float], impulses: Sequence[float],
                     t: np.ndarray) -> SegmentResponse:
    """Analytic response from rest to ideal impulses ``impulses`` [N m s] at ``impulse_times`` [s].

    Superposition of the damped unit-impulse responses of every impact with ``t_k < t``.
    ``t`` [s] has shape (n,); memory is O(n m).
    """
    t = np.asarray(t, dtype=float)
    tk = np.asarray(impulse_times, dtype=float)
    hk = np.asarray(impulses, dtype=float)
    if tk.shape != hk.shape:
        raise ValueError(f"impulse_times {tk.shape} and impulses {hk.shape} must have the same shape")
    j, wn, z, wd = segment.inertia, segment.natural_frequency, segment.damping_ratio, segment.damped_frequency
    s = t[:, None] - tk[None, :]
    active = s > 0.0
    s = np.where(active, s, 0.0)
    decay = np.exp(-z * wn * s)
    theta = np.where(active, decay * np.sin(wd * s) / (j * wd), 0.0) @ hk
    omega = np.where(active, decay * (np.cos(wd * s) - z * wn / wd * np.sin(wd * s)) / j, 0.0) @ hk
    return SegmentResponse(time=t, angle=theta, angular_velocity=omega, impulse_times=tk, impulses=hk)


def train_response(segment: StringSegment, train: ImpactTrain, t: np.ndarray) -> SegmentResponse:
    """Analytic response to the periodic train of ``train`` (cycles start at t = 0) on grid ``t``."""
    t = np.asarray(t, dtype=float)
    tk, hk = train.impulse_instants(float(t[-1]))
    return impulse_response(segment, tk, hk, t)


def _pulse_windows(impulse_times: np.ndarray, width: float, alignment: str) -> np.ndarray:
    if alignment == "onset":
        return impulse_times
    if alignment == "centre":
        return impulse_times - 0.5 * width
    raise ValueError(f"alignment={alignment!r} must be 'onset' or 'centre'")


def simulate_pulse_train(segment: StringSegment, impulse_times: Sequence[float], impulses: Sequence[float],
                         width: float, t: np.ndarray, alignment: str = "onset",
                         rtol: float = 1e-11, atol: float = 1e-13) -> SegmentResponse:
    """CasADi/CVODES simulation of the segment under half-sine pulses of width ``width`` [s].

    Each impulse H_k becomes ``(pi H_k / (2 w)) sin(pi (t - a_k) / w)`` on ``[a_k, a_k + w]``, with
    ``a_k = t_k`` (``alignment="onset"``) or ``t_k - w/2`` (``"centre"``); its integral is H_k.
    The time axis is cut at the output grid and at every pulse edge, and each piece is integrated
    by one time-scaled CVODES integrator (chained with ``mapaccum``), so the solver can never step
    over a pulse. States are scaled by the ideal-impulse amplitudes so that tolerances are relative.

    Parameters
    ----------
    t : output grid [s], increasing, t[0] = 0 (rest).  rtol, atol : CVODES tolerances (scaled states).
    """
    import casadi as ca

    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2 or t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise ValueError("t must be an increasing 1-D grid starting at 0")
    _positive("width", width)
    tk = np.asarray(impulse_times, dtype=float)
    hk = np.asarray(impulses, dtype=float)
    starts = _pulse_windows(tk, width, alignment)
    if starts.size and (starts[0] < 0.0 or np.any(np.diff(starts) <= width)):
        raise ValueError("pulses must start after t = 0 and must not overlap; reduce width")

    j, k, c = segment.inertia, segment.stiffness, segment.damping
    wn = segment.natural_frequency
    h_ref = float(np.max(np.abs(hk))) if hk.size else 1.0
    w_scale = h_ref / j
    th_scale = w_scale / wn

    x = ca.SX.sym("x", 2)
    tau = ca.SX.sym("tau")
    p = ca.SX.sym("p", 5)  # amplitude [N m], pulse start [s], width [s], piece start [s], piece length [s]
    amp, a0, wp, t0, dt = p[0], p[1], p[2], p[3], p[4]
    time = t0 + tau * dt
    torque = amp * ca.sin(math.pi * (time - a0) / wp)
    ode = ca.vertcat(x[1] * w_scale / th_scale,
                     (-k * th_scale * x[0] - c * w_scale * x[1] + torque) / (j * w_scale)) * dt
    integ = ca.integrator("piece", "cvodes", {"x": x, "p": p, "t": tau, "ode": ode}, 0.0, 1.0,
                          {"abstol": atol, "reltol": rtol, "max_num_steps": 100000})
    step = ca.Function("step", [x, p], [integ(x0=x, p=p)["xf"]])

    edges = np.concatenate([starts, starts + width])
    edges = edges[(edges > 0.0) & (edges < t[-1])]
    knots = np.unique(np.concatenate([t, edges]))
    lo, hi = knots[:-1], knots[1:]
    mid = 0.5 * (lo + hi)
    params = np.zeros((5, lo.size))
    params[2, :] = width
    params[3, :] = lo
    params[4, :] = hi - lo
    for a, h in zip(starts, hk):
        inside = (mid > a) & (mid < a + width)
        params[0, inside] = 0.5 * math.pi * h / width
        params[1, inside] = a
    run = step.mapaccum("run", lo.size)
    xs = np.array(run(ca.DM.zeros(2), ca.DM(params)))
    states = np.concatenate([np.zeros((2, 1)), xs], axis=1)
    idx = np.searchsorted(knots, t)
    return SegmentResponse(time=t, angle=states[0, idx] * th_scale, angular_velocity=states[1, idx] * w_scale,
                           impulse_times=tk, impulses=hk)


@dataclass(frozen=True)
class ConvergenceResult:
    """Finite-width pulses vs ideal impulses.

    widths [s], angle_errors and velocity_errors (max abs error relative to the max abs analytic
    value, on grid points outside every pulse), shape (n,); angle_rate, velocity_rate: fitted
    log-log slopes [-]; alignment: "onset" or "centre".
    """

    widths: np.ndarray
    angle_errors: np.ndarray
    velocity_errors: np.ndarray
    angle_rate: float
    velocity_rate: float
    alignment: str


def convergence_study(segment: StringSegment, train: ImpactTrain, widths: Sequence[float],
                      duration: float | None = None, n_grid: int = 1500,
                      alignment: str = "onset") -> ConvergenceResult:
    """Compare :func:`simulate_pulse_train` with :func:`impulse_response` for several widths.

    ``duration`` [s] defaults to one cycle; errors are taken on grid points outside the widest
    pulse window so that every width is judged on the same points.
    """
    widths = np.asarray(sorted(widths, reverse=True), dtype=float)
    duration = train.period if duration is None else float(duration)
    t = np.linspace(0.0, duration, n_grid)
    tk, hk = train.impulse_instants(duration)
    keep = tk < duration
    tk, hk = tk[keep], hk[keep]
    ref = impulse_response(segment, tk, hk, t)
    wmax = widths[0]
    lo = _pulse_windows(tk, wmax, alignment)
    outside = np.ones_like(t, dtype=bool)
    for a in lo:
        outside &= ~((t >= a - 1e-12) & (t <= a + wmax + 1e-12))
    ea, ev = [], []
    for w in widths:
        sim = simulate_pulse_train(segment, tk, hk, w, t, alignment=alignment)
        ea.append(np.max(np.abs(sim.angle - ref.angle)[outside]) / np.max(np.abs(ref.angle)))
        ev.append(np.max(np.abs(sim.angular_velocity - ref.angular_velocity)[outside])
                  / np.max(np.abs(ref.angular_velocity)))
    ea, ev = np.asarray(ea), np.asarray(ev)
    ra = float(np.polyfit(np.log(widths), np.log(ea), 1)[0])
    rv = float(np.polyfit(np.log(widths), np.log(ev), 1)[0])
    return ConvergenceResult(widths=widths, angle_errors=ea, velocity_errors=ev, angle_rate=ra,
                             velocity_rate=rv, alignment=alignment)
