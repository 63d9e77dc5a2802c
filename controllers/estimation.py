"""State and rock-factor estimation from surface measurements and delayed downhole telemetry.

Two estimators implement :class:`controllers.base.Estimator`:

* :class:`EKF` -- an extended Kalman filter on the torque-driven torsional string of
  :func:`toolbox.model.build_model` (``ModelConfig(coupling="none", top_drive="torque",
  string_elements=N)``), augmented with a rock factor ``rock_factor`` (a random walk that scales
  the bit torque: ``b0 -> b0 * rock``).  One CasADi Function does the RK4 prediction over a drive
  sample, the exact discrete Jacobian, the measurement update (Joseph form) and the innovation
  gate.  Delayed downhole bit-speed samples (a window mean, seconds late) are fused at the time
  they were taken: the filter rolls back to the start of the window in its ring buffer, carries
  the window integral of the bit speed as an extra state while it re-runs the stored surface
  updates, updates on the window mean and re-propagates to now.
* :class:`MHE` -- a moving-horizon estimator (multiple shooting on a decimated grid with the same
  symbolic model, Gauss-Newton SQP with ``qrqp``) whose arrival cost and inter-solve prediction
  come from an internal :class:`EKF`.

:func:`estimate_errors` scores a :class:`toolbox.closed_loop.ClosedLoopResult` against the plant's
truth (bit-speed RMS error, normalised estimation error squared).

The dynamics are never re-typed here: every expression is derived from the ``rhs`` and ``y`` of
the symbolic model.  Units are SI throughout; see docs/estimation.md for the tuning and the
measured figures.
"""

from __future__ import annotations

import math
import os
import time as _time
from collections import deque
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.stats import chi2

from toolbox.buffered import BufferedFunction
from toolbox.closed_loop import ClosedLoopResult
from toolbox.design_basis import DesignBasis
from toolbox.design_model import DesignModel, design_model
from toolbox.model import ModelConfig, SymbolicModel, build_model

from .base import ControlContext, Estimate, Estimator, Measurement

__all__ = ["EKF", "MHE", "EstimatorModel", "estimator_model", "EstimationErrors", "estimate_errors",
           "rock_factor_truth", "ROCK_FACTOR", "DISTURBANCE", "FRICTION_SCALE", "MEASURED"]

#: Name of the estimated parameter: the bit-torque scale ``b0(t) / b0_nominal`` (dimensionless).
ROCK_FACTOR = "rock_factor"

#: Name of the estimated unmodelled torque on the bit [N m] (positive in the drilling direction): the builder's
#: ``bit_torque_disturbance`` input, carried as a random-walk state (``EKF(disturbance=True)``).
DISTURBANCE = "bit_torque_disturbance"

#: Name of the estimated scale [-] on the design model's along-string contact friction (both friction factors times
#: it; ``EKF(friction_scale=True)``): the friction factors' error, distributed over the string as the friction is.
FRICTION_SCALE = "friction_scale"

#: Surface measurements the estimators fuse every drive sample (the top-drive speed is a state,
#: the surface torque a model output).
MEASURED = ("top_drive_speed", "surface_torque")


# ------------------------------------------------------------------------------------------------
# The estimator's model: the symbolic plant, augmented and discretised
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EstimatorModel:
    """The reduced symbolic model with the rock factor, its RK4 map and the measurement model.

    Attributes
    ----------
    model : SymbolicModel
        ``build_model(ModelConfig(coupling="none", top_drive="torque", string_elements=N))``.
    names : tuple of str
        Estimated quantities: the model's states, then ``rock_factor`` (and ``bit_torque_disturbance``);
        ``n = nx + 1`` (+ 1).
    sample_time : float
        Drive sample time ``Ts`` [s] of the discrete map.
    substeps : int
        RK4 steps per drive sample.
    delays : ndarray, shape (2,)
        First-order delay compensation of the two surface measurements [s] (see :func:`estimator_model`).
    xa, u, p : casadi.SX
        Augmented state (n), input (nu) and parameter (np) symbols.
    rhs : casadi.SX
        Augmented right-hand side ``[f(x, u, p) with b0 -> b0 rock; 0]`` (n).
    step : casadi.Function
        ``(x, u, p) -> x+``: RK4 over ``Ts`` with ``u`` held.
    step_jacobian : casadi.Function
        ``(x, u, p) -> dx+/dx`` (exact, by casadi.jacobian of the RK4 expression), shape (n, n).
    measure : casadi.Function
        ``(x, u, p) -> y_hat`` (2): predicted measured top-drive speed [rad/s] and surface torque [N m].
    measure_jacobian : casadi.Function
        ``(x, u, p) -> dy_hat/dx``, shape (2, n).
    bit_speed_index : int
        Index of ``bit_speed`` in ``names``.
    """

    model: SymbolicModel
    names: tuple[str, ...]
    sample_time: float
    substeps: int
    delays: np.ndarray
    xa: ca.SX
    u: ca.SX
    p: ca.SX
    rhs: ca.SX
    step: ca.Function
    step_jacobian: ca.Function
    measure: ca.Function
    measure_jacobian: ca.Function
    bit_speed_index: int

    @property
    def n(self) -> int:
        return self.xa.numel()

    @property
    def nx(self) -> int:
        return self.model.nx

    def rk4(self, x, u, p, dt: float, substeps: int):
        """RK4 of the augmented right-hand side over ``dt`` [s] in ``substeps`` steps, ``u`` held (symbolic)."""
        return _rk4(ca.Function("f_aug", [self.xa, self.u, self.p], [self.rhs]), x, u, p, dt, substeps)


def _rk4(f: ca.Function, x, u, p, dt: float, substeps: int):
    """Classical RK4 of ``x' = f(x, u, p)`` over ``dt`` [s] in ``substeps`` equal steps (symbolic)."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, u, p)
        k2 = f(x + 0.5 * h * k1, u, p)
        k3 = f(x + 0.5 * h * k2, u, p)
        k4 = f(x + h * k3, u, p)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


_MODEL_CACHE: dict = {}


def estimator_model(string_elements: int = 1, bit_rock: str = "tucker-wang", sample_time: float = 0.01,
                    substeps: int = 4, delays: tuple[float, float] = (0.0, 0.0),
                    disturbance: bool = False, lumped_friction=None, friction_scale: bool = False) -> EstimatorModel:
    """The estimator's model (cached: building it costs ~0.1 s).

    Parameters
    ----------
    string_elements : int
        N of the reduced string (1: the paper's pendulum).
    bit_rock : str
        Bit-rock law of the model (the plant's law is design knowledge).
    sample_time : float
        Drive sample time ``Ts`` [s].
    substeps : int
        RK4 steps per sample (4: h = 2.5 ms at 100 Hz; the fastest pole of the N = 1 model, the
        creeping bit ``W b0 (b1 + b2) / I_m`` = 120 1/s at 220 kN, gives ``h lambda`` = 0.3, well
        inside RK4's stability region; against 64 substeps the bit speed after one sample differs by
        at most 3e-7 rad/s, at break-out from creep).
    delays : (float, float)
        Delay compensation [s] of the measured top-drive speed and surface torque: the model's
        measurement is ``y(x) - d dy/dt`` with ``dy/dt = (dy/dx) f(x, u)`` from the symbolic model
        (a first-order Taylor step back in time).  See :meth:`EKF.measurement_delays`.
    disturbance : bool
        Carry the unmodelled bit torque ``bit_torque_disturbance`` [N m] as a last state (a random
        walk): the builder's input of that name (``ModelConfig(disturbance_input=True)``: a torque on
        the bottom node, positive in the drilling direction) with its symbol substituted by the state.
    lumped_friction : toolbox.drillstring.LumpedFriction, optional
        The design model's along-string contact friction on its nodes (``ModelConfig(lumped_friction=...)``;
        toolbox/design_model.py).
    friction_scale : bool
        Carry ``friction_scale`` [-] as a last state (a random walk): both friction factors times it, substituted
        in the model's expressions like the rock factor in ``b0`` (needs ``lumped_friction``).

    Returns
    -------
    EstimatorModel
    """
    key = (string_elements, bit_rock, float(sample_time), int(substeps), tuple(float(d) for d in delays),
           bool(disturbance), lumped_friction, bool(friction_scale))
    if friction_scale and lumped_friction is None:
        raise ValueError("friction_scale needs a model that carries the string's friction (lumped_friction)")
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    model = build_model(ModelConfig(coupling="none", top_drive="torque", string_elements=string_elements,
                                    bit_rock=bit_rock, disturbance_input=bool(disturbance),
                                    lumped_friction=lumped_friction))
    p = model.p
    b0 = p[model.parameter_names.index("b0")]
    rock = ca.SX.sym(ROCK_FACTOR)
    # T_bit = W b0 f(w) is linear in b0: substituting b0 -> b0 rock scales the bit torque by rock.
    rhs = ca.substitute(model.rhs, b0, b0 * rock)
    y = ca.substitute(model.y, b0, b0 * rock)
    extra, names = [rock], tuple(model.state_names) + (ROCK_FACTOR,)
    u = model.u
    if disturbance:
        # The disturbance input becomes a state: the same expressions, its symbol substituted.
        i = model.input_index(DISTURBANCE)
        dist = ca.SX.sym(DISTURBANCE)
        rhs, y = ca.substitute(rhs, model.u[i], dist), ca.substitute(y, model.u[i], dist)
        u = ca.vertcat(*[model.u[j] for j in range(model.nu) if j != i])
        extra, names = extra + [dist], names + (DISTURBANCE,)
    if friction_scale:
        # mu_k -> mu_k scale in every row: the friction (and the small axial drag) scales with it.
        scale = ca.SX.sym(FRICTION_SCALE)
        for name in ("friction_factor_cased", "friction_factor_open_hole"):
            mu = p[model.parameter_names.index(name)]
            rhs, y = ca.substitute(rhs, mu, mu * scale), ca.substitute(y, mu, mu * scale)
        extra, names = extra + [scale], names + (FRICTION_SCALE,)
    xa = ca.vertcat(model.x, *extra)
    rhs_a = ca.vertcat(rhs, ca.SX.zeros(len(extra)))
    # Measurements: the top-drive speed (a state) and the surface torque (a model output), each
    # shifted back by its delay with the model's own time derivative.
    y_meas = ca.vertcat(xa[model.state_index("top_drive_speed")], y[model.output_index("surface_torque")])
    ydot = ca.jtimes(y_meas, xa, rhs_a)
    d = ca.DM(list(delays))
    y_hat = y_meas - d * ydot
    measure = ca.Function("measure", [xa, u, p], [y_hat], ["x", "u", "p"], ["y"])
    measure_jac = ca.Function("measure_jacobian", [xa, u, p], [ca.jacobian(y_hat, xa)],
                              ["x", "u", "p"], ["H"])
    x_next = _rk4(ca.Function("f_aug", [xa, u, p], [rhs_a]), xa, u, p, sample_time, substeps)
    step = ca.Function("rk4_step", [xa, u, p], [x_next], ["x", "u", "p"], ["x_next"])
    step_jac = ca.Function("rk4_step_jacobian", [xa, u, p], [ca.jacobian(x_next, xa)],
                           ["x", "u", "p"], ["A"])
    em = EstimatorModel(model=model, names=names, sample_time=float(sample_time), substeps=int(substeps),
                        delays=np.asarray(delays, float), xa=xa, u=u, p=p, rhs=rhs_a, step=step,
                        step_jacobian=step_jac, measure=measure, measure_jacobian=measure_jac,
                        bit_speed_index=names.index("bit_speed"))
    _MODEL_CACHE[key] = em
    return em


def _ekf_function(em: EstimatorModel, integrate_bit_speed: bool = False) -> ca.Function:
    """One EKF cycle as one CasADi Function (cached on ``em``).

    ``(xP, u, y, p, Q, R, thr, use) -> out`` with ``xP = [x; vec(P)]`` (column-major) and
    ``out = [x+; vec(P+); innovation (2); NIS; accepted; vec(S) (4)]``.  The prediction is RK4 over
    ``Ts`` with the exact Jacobian ``A``; ``P- = A P A' + Q``; the update uses the Joseph form
    ``(I - K H) P- (I - K H)' + K R K'`` (symmetrised).  The measurement is rejected (prediction
    kept) when ``NIS = nu' S^-1 nu > thr`` or ``use = 0``.

    With ``integrate_bit_speed`` the state carries one more entry, ``z' = bit_speed`` (the
    integral of the bit speed over a telemetry window), integrated with the same RK4 steps; ``Q``
    is then (n + 1) x (n + 1).
    """
    cache = em.__dict__.setdefault("_functions", {})
    if integrate_bit_speed in cache:
        return cache[integrate_bit_speed]
    n0 = em.n
    if integrate_bit_speed:
        z = ca.SX.sym("window_integral")
        xs = ca.vertcat(em.xa, z)
        rhs = ca.vertcat(em.rhs, em.xa[em.bit_speed_index])
        f = ca.Function("f_window", [xs, em.u, em.p], [rhs])
        x_next = _rk4(f, xs, em.u, em.p, em.sample_time, em.substeps)
        step = ca.Function("step_w", [xs, em.u, em.p], [x_next])
    else:
        xs = em.xa
        step = em.step
    n = xs.numel()
    xP = ca.SX.sym("xP", n + n * n)
    x = xP[:n]
    P = ca.reshape(xP[n:], n, n)
    u = ca.SX.sym("u", em.u.numel())
    y = ca.SX.sym("y", 2)
    p = ca.SX.sym("p", em.p.numel())
    Q = ca.SX.sym("Q", n, n)
    R = ca.SX.sym("R", 2, 2)
    thr = ca.SX.sym("thr")
    use = ca.SX.sym("use")
    # Prediction: the exact Jacobian of the discrete (RK4) map.
    xs_sym = ca.SX.sym("xs", n)
    A_fun = ca.Function("A", [xs_sym, u, p], [ca.jacobian(step(xs_sym, u, p), xs_sym)])
    x_pred = step(x, u, p)
    A = A_fun(x, u, p)
    P_pred = A @ P @ A.T + Q
    # Update on the predicted state.
    y_hat = em.measure(x_pred[:n0], u, p)
    H = ca.horzcat(em.measure_jacobian(x_pred[:n0], u, p), ca.SX.zeros(2, n - n0))
    nu = y - y_hat
    S = H @ P_pred @ H.T + R
    S = 0.5 * (S + S.T)
    S_inv = ca.inv(S)           # 2 x 2: closed form
    K = P_pred @ H.T @ S_inv
    nis = ca.dot(nu, S_inv @ nu)
    accepted = ca.if_else(ca.logic_and(nis <= thr, use > 0.5), 1, 0)
    IKH = ca.SX.eye(n) - K @ H
    P_upd = IKH @ P_pred @ IKH.T + K @ R @ K.T
    x_new = ca.if_else(accepted, x_pred + K @ nu, x_pred)
    P_new = ca.if_else(accepted, P_upd, P_pred)
    P_new = 0.5 * (P_new + P_new.T)
    out = ca.vertcat(x_new, ca.vec(P_new), nu, nis, accepted, ca.vec(S))
    fun = ca.Function("ekf_cycle_w" if integrate_bit_speed else "ekf_cycle", [xP, u, y, p, Q, R, thr, use],
                      [out], ["xP", "u", "y", "p", "Q", "R", "thr", "use"], ["out"])
    cache[integrate_bit_speed] = fun
    return fun


# ------------------------------------------------------------------------------------------------
# EKF
# ------------------------------------------------------------------------------------------------
class EKF(Estimator):
    """Extended Kalman filter of the torsional string and the rock factor.

    State ``(top_drive_speed [rad/s], twist [rad], bit_speed [rad/s], rock_factor [-])`` for N = 1
    (the model's states then ``rock_factor`` for N > 1), then ``bit_torque_disturbance [N m]`` when it
    carries the disturbance (``disturbance``; by default), or ``friction_scale [-]`` in its
    place (``friction_scale``).  Input: the measured applied motor torque
    ``measurement.motor_torque`` [N m] (held over the last sample).  Measurements every drive
    sample: ``top_drive_speed`` [rad/s] and ``surface_torque`` [N m]; now and then a downhole
    bit-speed window mean [rad/s], fused at the time it was taken (roll-back in a ring buffer).

    Parameters
    ----------
    string_elements : int
        N of the estimator's string model (default 1).
    string_friction : bool
        The design model carries the basis string's along-string contact friction on its nodes
        (:func:`toolbox.design_model.design_model`'s ``friction``; default ``False``: measured worse on
        ``field-deviated-5km``, docs/robustness.md).
    friction_scale : bool
        Carry ``friction_scale`` [-], a random-walk scale on both friction factors of the design model's
        along-string friction (default ``False``; only where the design model carries the friction), instead of
        the bit-torque disturbance (the two, like the rock factor, are one direction at an operating point: the
        default disturbance is then off, the rock factor held).  Its prior std and walk follow the disturbance's
        derivation: ``disturbance_change`` (the issue's +-30 % spread of the friction factor) drifted through in
        ``disturbance_time``.
    substeps : int
        RK4 steps per drive sample (default 4).
    speed_noise, torque_noise : float, optional
        Measurement standard deviations [rad/s], [N m]; default the rig's ``speed_noise`` and
        ``torque_noise`` times ``noise_inflation``.
    noise_inflation : float
        Factor on the rig's sensor standard deviations (default 1.0: with the delay compensation
        the remaining filter mismatch is far below the noise; docs/estimation.md).
    telemetry_noise : float, optional
        Standard deviation of a downhole sample [rad/s]; default the rig's ``telemetry_noise``.
    top_drive_torque_psd, bit_torque_psd : float
        Spectral densities [N^2 m^2 s] of white disturbance torques on the top drive and on each
        string node (defaults 1e4 and 3e3: per drive sample, torque impulses of 10 and 5.5 N m s
        rms, i.e. speed steps of 3.4e-3 rad/s on the top drive and 0.012 rad/s on the bit).  They
        stand for what the pendulum does not model -- the string's higher modes, seen at the
        surface -- rather than for the (noise-free) N = 1 plant; below ~3e2 on the top drive the
        filter diverges at start-up on an N = 10 plant (docs/estimation.md).
    twist_psd : float
        Spectral density of a white twist-rate disturbance [rad^2/s] (default 1e-8).
    rock_walk : float, optional
        Random-walk intensity of the rock factor [1/s] (variance growth per second; default 2e-4:
        a 1-sigma drift of 0.014 in 1 s, 0.14 in 100 s; a 30 % step is tracked to 5 % in ~2 s).
        With the disturbance the default is 0 and the rock factor is held at 1 (prior std 1e-4): at an
        operating point the two are one direction of the linearisation (both scale the bit torque alone;
        tests/test_disturbance_estimation.py), and carried together they drift along it without bound
        (measured on ``field-vertical-5km``: rock 12.9 against a +55 kN m disturbance; docs/estimation.md).
    disturbance : bool, optional
        Carry ``bit_torque_disturbance`` [N m], a random-walk torque on the bit (the builder's
        ``disturbance_input``, positive in the drilling direction), with the rock factor held at 1.
        Default (``None``): on, on every design basis, unless the filter carries ``friction_scale``.  The
        design model always lacks something that acts as a torque: on a field string the along-string
        friction and steady mud drag (on the pendulum's single inertia a torque on the pipe and one on the
        bit are the same); on any plant a damping or a law's shape unlike the designer's.  A rock factor
        walks to its clip to explain such errors (measured over ten draws of startup-severe: 2 of 10 with
        the rock factor end in stick-slip with 96-98 % fallbacks and an 11 rad/s bit-speed error, none
        with the disturbance; docs/robustness.md), and it is exactly the parameter the benchmark's
        unannounced events move (issue 18).  The disturbance absorbs a b0 or WOB change too (a bit-torque
        change), so the prediction holds the bit torque at the operating speed but not its slope.
        ``disturbance=False`` is the rock-factor filter (``rock_walk`` 2e-4).
    disturbance_change, disturbance_time : float
        The disturbance's prior std is ``disturbance_change T0`` and its random-walk intensity
        ``(disturbance_change T0)^2 / disturbance_time`` [N^2 m^2 / s], ``T0`` the design model's steady bit
        torque at the operating point (:meth:`design_torque`; 5.9 kN m at 220 kN, 12.57 rad/s).  Defaults
        0.3 and 600 s: the issue's spreads of b0 and of the friction factor (+-30 %), drifted through in
        10 minutes; relative to ``T0`` that is 1.5e-4 1/s, the rock factor's 2e-4 1/s, so the disturbance
        tracks a 30 % bit-torque step as fast as the rock factor did (72 N m in 1 s at 1 sigma).
    initial_std : dict, optional
        Initial standard deviations by name; defaults: speeds 0.05 rad/s, twists 0.005 rad, rock
        factor 0.2.  The initial mean is the rest state (all zeros) with ``rock_factor`` = 1.
    gate_probability : float
        Chi-square quantile of the innovation gate (default 0.999; 2 degrees of freedom for the
        surface pair, 1 for a downhole sample).
    gate_window, gate_max_rejections : int
        ``Estimate.consistent`` is False while more than ``gate_max_rejections`` of the last
        ``gate_window`` surface samples failed the gate (defaults 20 and 5).
    inconsistency_inflation : float
        While inconsistent, the gate is open (every measurement is fused: persistent rejections
        mean the model is off, not the sensors) and the predicted covariance is multiplied by this
        factor each sample (default 1.02, a fading memory of ~50 samples) so the filter re-learns;
        the inflation stops while any standard deviation exceeds 10 times its initial value.
    buffer_time : float
        Length of the ring buffer [s] (default 8 s: twice the telemetry latency + window, 4 s).
    delay_compensation : bool
        Compensate the measurements' delays (the drive's 5 ms filters and the surface torque's
        one-sample mean; :meth:`measurement_delays`).
    record : bool
        Keep every returned mean and covariance (:attr:`history`) for :func:`estimate_errors`.
    """

    name = "ekf"

    def __init__(self, string_elements: int = 1, substeps: int = 4, speed_noise: float | None = None,
                 torque_noise: float | None = None, noise_inflation: float = 1.0,
                 telemetry_noise: float | None = None, top_drive_torque_psd: float = 1e4,
                 bit_torque_psd: float = 3e3, twist_psd: float = 1e-8, rock_walk: float | None = None,
                 initial_std: dict | None = None, gate_probability: float = 0.999, gate_window: int = 20,
                 gate_max_rejections: int = 5, inconsistency_inflation: float = 1.02,
                 open_gate_when_inconsistent: bool = True, buffer_time: float = 8.0,
                 delay_compensation: bool = True, record: bool = False, disturbance: bool | None = None,
                 disturbance_change: float = 0.3, disturbance_time: float = 600.0,
                 string_friction: bool = False, friction_scale: bool = False):
        if string_friction not in (True, False) or friction_scale not in (True, False):
            raise ValueError(f"string_friction = {string_friction!r}, friction_scale = {friction_scale!r}: "
                             "must be true or false")
        self.string_friction, self.friction_scale_option = bool(string_friction), bool(friction_scale)
        if not (math.isfinite(disturbance_change) and disturbance_change >= 0
                and math.isfinite(disturbance_time) and disturbance_time > 0):
            raise ValueError(f"disturbance_change = {disturbance_change!r}, disturbance_time = {disturbance_time!r}: "
                             "need a finite change >= 0 and a finite time > 0")
        self.disturbance_option = None if disturbance is None else bool(disturbance)
        self.rock_walk_option = None if rock_walk is None else float(rock_walk)
        self.disturbance = bool(disturbance)
        rock_walk = 2e-4 if rock_walk is None else rock_walk
        self.disturbance_change, self.disturbance_time = float(disturbance_change), float(disturbance_time)
        for label, v in (("noise_inflation", noise_inflation), ("top_drive_torque_psd", top_drive_torque_psd),
                         ("bit_torque_psd", bit_torque_psd), ("twist_psd", twist_psd), ("rock_walk", rock_walk),
                         ("buffer_time", buffer_time)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{label} = {v!r}: must be finite and >= 0")
        if not 0.5 < gate_probability < 1.0:
            raise ValueError(f"gate_probability = {gate_probability!r}: must lie in (0.5, 1)")
        if not (math.isfinite(inconsistency_inflation) and inconsistency_inflation >= 1.0):
            raise ValueError(f"inconsistency_inflation = {inconsistency_inflation!r}: must be >= 1")
        if not (isinstance(string_elements, int) and string_elements >= 1 and isinstance(substeps, int)
                and substeps >= 1):
            raise ValueError("string_elements and substeps must be integers >= 1")
        self.string_elements, self.substeps = string_elements, substeps
        self.speed_noise, self.torque_noise, self.noise_inflation = speed_noise, torque_noise, float(noise_inflation)
        self.telemetry_noise = telemetry_noise
        self.top_drive_torque_psd, self.bit_torque_psd = float(top_drive_torque_psd), float(bit_torque_psd)
        self.twist_psd, self.rock_walk = float(twist_psd), float(rock_walk)
        self.initial_std = dict(initial_std or {})
        self.gate_probability = float(gate_probability)
        self.gate_window, self.gate_max_rejections = int(gate_window), int(gate_max_rejections)
        self.inconsistency_inflation = float(inconsistency_inflation)
        self.open_gate_when_inconsistent = bool(open_gate_when_inconsistent)
        self.buffer_time, self.delay_compensation, self.record = float(buffer_time), bool(delay_compensation), record
        self.em: EstimatorModel | None = None
        self.design_model: DesignModel | None = None
        self.names: tuple[str, ...] = ()
        self.history: dict[str, list] = {"t": [], "mean": [], "covariance": []}

    # -- set-up -------------------------------------------------------------------------------------
    @staticmethod
    def measurement_delays(context: ControlContext) -> tuple[float, float]:
        """Delays [s] of the measured top-drive speed and surface torque behind the state at ``t_k``.

        The drive's first-order filter ``y_k = a y_(k-1) + (1 - a) s_k`` (``a = exp(-Ts/tau)``)
        delays a ramp by ``a Ts / (1 - a)`` (1.57 ms for tau = 5 ms at Ts = 10 ms).  The drive's
        surface torque ``T_m - J_td dw/dt`` uses the filtered speed's difference over the last
        sample, so it is the filtered *mean* string torque over ``[t_(k-1), t_k]``: another
        ``Ts / 2`` (6.57 ms in all).
        """
        from toolbox.rig import lag_coefficient
        ts = context.drive_sample_time
        s = context.rig.sensors

        def lag(tau):
            a = lag_coefficient(ts, tau)
            return a * ts / (1.0 - a) if a < 1.0 else 0.0

        return lag(s.speed_filter_time), 0.5 * ts + lag(s.torque_filter_time)

    def declare(self, basis: DesignBasis, bit_rock: str = "tucker-wang") -> DesignModel:
        """The design model this filter predicts with (``string_elements``: 1, the fitted pendulum of the basis;
        more, its coarse string: :func:`toolbox.design_model.design_model`)."""
        return design_model(basis, self.string_elements, bit_rock, "torque", self.string_friction)

    def reset(self, context: ControlContext) -> None:
        ts = context.drive_sample_time
        delays = self.measurement_delays(context) if self.delay_compensation else (0.0, 0.0)
        self.design_model = dm = self.declare(context.design, context.config.bit_rock)
        self.friction_scale = self.friction_scale_option and dm.config.lumped_friction is not None
        self.disturbance = self.carries_disturbance(context)
        if self.disturbance and self.friction_scale:
            raise ValueError("EKF: friction_scale and the bit-torque disturbance are one direction at an operating point "
                             "(tests/test_string_friction.py): carry one (disturbance = false with friction_scale)")
        if self.rock_walk_option is None:
            self.rock_walk = 0.0 if self.disturbance or self.friction_scale else 2e-4
        self.em = em = estimator_model(self.string_elements, context.config.bit_rock, ts, self.substeps, delays,
                                       self.disturbance, dm.config.lumped_friction, self.friction_scale)
        self.names = em.names
        self._rock = em.names.index(ROCK_FACTOR)
        self.torque_scale = self.design_torque(dm.params, context.config.bit_rock)
        self.n = n = em.n
        self.ts = ts
        self.p = em.model.parameter_vector(dm.params)
        sens, tel = context.rig.sensors, context.rig.telemetry
        sw = self.speed_noise if self.speed_noise is not None else self.noise_inflation * sens.speed_noise
        st = self.torque_noise if self.torque_noise is not None else self.noise_inflation * sens.torque_noise
        if not (sw > 0 and st > 0):
            raise ValueError(f"measurement noise std ({sw}, {st}) must be > 0 for the EKF")
        self.R = np.diag([sw**2, st**2])
        self.telemetry_std = float(self.telemetry_noise if self.telemetry_noise is not None else tel.telemetry_noise)
        self.telemetry_std = max(self.telemetry_std, 1e-3)
        self.telemetry_window = float(tel.telemetry_window)
        self.Q = self.process_noise(context)
        self.threshold = float(chi2.ppf(self.gate_probability, 2))
        self.threshold_telemetry = float(chi2.ppf(self.gate_probability, 1))
        # The cycle Functions, called through buffers; p, Q, R are written once.
        self._fun = BufferedFunction(_ekf_function(em))
        self._fun_w = None
        self._constants(self._fun, self.Q)
        # Initial mean and covariance: the rest state, rock factor 1.
        x0 = np.zeros(n)
        x0[self._rock] = 1.0
        if self.friction_scale:
            x0[em.names.index(FRICTION_SCALE)] = 1.0
        std = np.array([self._initial_std(name) for name in self.names])
        self.x, self.P = x0, np.diag(std**2)
        self._P0_diag = std**2
        self.t = None
        # Ring buffer: posterior (x, P) at t_k and the data of the cycle that ended at t_k
        # (input u, measurement y, use flag, gate threshold and covariance inflation applied).
        self._cap = int(round(self.buffer_time / ts)) + 2
        self._bt = np.full(self._cap, np.nan)
        self._bx = np.zeros((self._cap, n))
        self._bP = np.zeros((self._cap, n, n))
        self._bu = np.zeros(self._cap)
        self._by = np.zeros((self._cap, 2))
        self._buse = np.zeros(self._cap)
        self._bthr = np.zeros(self._cap)
        self._binf = np.ones(self._cap)
        self._bacc = np.zeros(self._cap, bool)
        self._k = -1
        self._recent = deque(maxlen=self.gate_window)
        self.consistent = True
        self.counters = {"updates": 0, "rejected": 0, "gate_failed": 0, "gate_open_samples": 0,
                         "inconsistent_samples": 0, "telemetry_received": 0, "telemetry_fused": 0,
                         "telemetry_rejected": 0, "telemetry_out_of_buffer": 0}
        self.last_nis = float("nan")
        self.last_innovation = np.full(2, np.nan)
        self.telemetry_log: list[dict] = []
        self.history = {"t": [], "mean": [], "covariance": []}

    def _constants(self, fun: BufferedFunction, Q: np.ndarray) -> None:
        fun.inputs[3][:] = self.p
        fun.inputs[4][:] = Q.ravel(order="F")
        fun.inputs[5][:] = self.R.ravel(order="F")

    def _initial_std(self, name: str) -> float:
        if name in self.initial_std:
            return float(self.initial_std[name])
        if name == ROCK_FACTOR:
            # held at 1 while the disturbance carries the bit-torque error (not 0: the MHE factors P)
            return 1e-4 if (self.disturbance or self.friction_scale) and self.rock_walk == 0.0 else 0.2
        if name == DISTURBANCE:
            return self.disturbance_change * self.torque_scale
        if name == FRICTION_SCALE:
            return self.disturbance_change
        if "twist" in name:
            return 0.005
        return 0.05

    def process_noise(self, context: ControlContext) -> np.ndarray:
        """The discrete process-noise covariance per drive sample, shape (n, n).

        ``Q = diag(q_i) Ts`` with ``q = S_td / J_td^2`` on the top-drive speed, ``S_bit / J_j^2`` on
        each string node speed (``J_j`` the node's inertia: ``I_m`` for N = 1), ``twist_psd`` on
        each twist and ``rock_walk`` on the rock factor.
        """
        dm = getattr(self, "design_model", None)
        params, ts = (context.params if dm is None else dm.params), context.drive_sample_time
        N = self.string_elements
        if N == 1:
            node_inertia = [params["string_inertia"]]
        else:
            I_p = 3.0 * (params["string_inertia"] - params["bha_inertia"])
            node_inertia = [I_p / N] * (N - 1) + [I_p / (2 * N) + params["bha_inertia"]]
        q = []
        node = 0
        for name in self.names:
            if name == "top_drive_speed":
                q.append(self.top_drive_torque_psd / params["top_drive_inertia"] ** 2)
            elif "twist" in name:
                q.append(self.twist_psd)
            elif name == ROCK_FACTOR:
                q.append(self.rock_walk)
            elif name == DISTURBANCE:
                q.append(self.disturbance_walk)
            elif name == FRICTION_SCALE:
                q.append(self.disturbance_change ** 2 / self.disturbance_time)
            else:  # pipe_speed_j ..., bit_speed: the string's nodes, top to bottom
                q.append(self.bit_torque_psd / node_inertia[node] ** 2)
                node += 1
        return np.diag(np.asarray(q) * ts)

    # -- the cycle ----------------------------------------------------------------------------------
    def _cycle(self, x, P, u, y, use, thr, inflate=1.0, fun: BufferedFunction | None = None):
        """One predict + update through the buffered Function: ``(x+, P+, innovation, NIS, accepted)``."""
        fun = fun or self._fun
        n = len(x)
        a = fun.inputs
        a[0][:n] = x
        a[0][n:] = (P * inflate).ravel(order="F") if inflate != 1.0 else P.ravel(order="F")
        a[1][0] = u
        a[2][:] = y
        a[6][0] = thr
        a[7][0] = use
        out = fun.evaluate()[0]
        i = n + n * n
        # Copies: the result buffer is overwritten by the next call.
        return out[:n].copy(), out[n:i].reshape(n, n, order="F").copy(), out[i:i + 2].copy(), float(out[i + 2]), \
            bool(out[i + 3] > 0.5)

    def _push(self, t, x, P, u, y, use, thr, inflate, acc):
        self._k += 1
        j = self._k % self._cap
        self._bt[j], self._bx[j], self._bP[j], self._bu[j], self._by[j] = t, x, P, u, y
        self._buse[j], self._bthr[j], self._binf[j], self._bacc[j] = use, thr, inflate, acc

    def update(self, t: float, measurement: Measurement) -> Estimate:
        """Fuse the measurement of drive sample ``t`` [s]; return the estimate at ``t``.

        ``measurement.motor_torque`` drives the prediction from the last sample; a downhole sample,
        when one arrived, is fused at its taken time (:meth:`fuse_telemetry`).
        """
        if self.em is None:
            raise RuntimeError("EKF.update before reset(context)")
        y = np.array([measurement.top_drive_speed, measurement.surface_torque], float)
        use = 1.0 if np.all(np.isfinite(y)) else 0.0
        if not use:
            y = np.zeros(2)
        u = float(measurement.motor_torque)
        if self.t is None:
            # t0: the prior (the rest state) is the estimate; the first cycle starts from it.
            self._push(t, self.x, self.P, u, y, 0.0, self.threshold, 1.0, True)
        else:
            gate_open = not self.consistent and self.open_gate_when_inconsistent
            thr = math.inf if gate_open else self.threshold
            # Fading memory while inconsistent, bounded: no standard deviation beyond 10x its initial value.
            inflate = (self.inconsistency_inflation
                       if not self.consistent and np.all(np.diag(self.P) < 100.0 * self._P0_diag) else 1.0)
            x, P, nu, nis, acc = self._cycle(self.x, self.P, u, y, use, thr, inflate)
            self.x, self.P = self._clip(x), P
            c = self.counters
            c["updates"] += 1
            self.last_nis, self.last_innovation = nis, nu
            failed = bool(use) and not nis <= self.threshold
            c["gate_failed"] += failed
            c["rejected"] += bool(use) and not acc
            c["gate_open_samples"] += gate_open
            self._recent.append(failed)
            self.consistent = sum(self._recent) <= self.gate_max_rejections
            c["inconsistent_samples"] += not self.consistent
            self._push(t, self.x, self.P, u, y, use, thr, inflate, acc)
        self.t = t
        if measurement.bit_speed_sample is not None and measurement.bit_speed_sample_time is not None:
            self.fuse_telemetry(float(measurement.bit_speed_sample), float(measurement.bit_speed_sample_time))
        return self.estimate()

    def summary(self) -> dict:
        """The run's counters (updates, gate, telemetry) and the estimated quantities, JSON-ready."""
        return {"estimator": self.name, "string_elements": self.string_elements, "names": list(self.names),
                "disturbance": bool(self.disturbance), "counters": dict(getattr(self, "counters", {}))}

    def estimate(self) -> Estimate:
        """The current estimate (mean, covariance) as an :class:`~toolbox.closed_loop.Estimate`."""
        est = Estimate(self.t, self.names, self.x.copy(), self.P.copy(), self.em.nx, self.consistent)
        if self.record:
            self.history["t"].append(self.t)
            self.history["mean"].append(est.mean)
            self.history["covariance"].append(est.covariance)
        return est

    def _clip(self, x):
        # The rock factor is a positive scale: keep it in [0.05, 20] (reached only in the mismatched
        # start-up of an N = 10 plant, docs/estimation.md).
        x[self._rock] = min(max(x[self._rock], 0.05), 20.0)
        if getattr(self, "friction_scale", False):
            i = self.names.index(FRICTION_SCALE)
            x[i] = min(max(x[i], 0.05), 5.0)
        return x

    def carries_disturbance(self, context: ControlContext) -> bool:
        """Whether the filter carries ``bit_torque_disturbance``: as set, else (``disturbance=None``) on every design
        basis, unless it carries the friction scale instead (the two are one direction at an operating point)."""
        if self.disturbance_option is not None:
            return self.disturbance_option
        return not getattr(self, "friction_scale", False)

    @staticmethod
    def design_torque(params, bit_rock: str = "tucker-wang") -> float:
        """The design model's steady bit torque ``W b0 f(surface_speed)`` [N m]: the disturbance's scale."""
        from toolbox.bitrock import bit_rock_torque
        values = params.as_dict() if hasattr(params, "as_dict") else dict(params)
        return abs(float(bit_rock_torque(bit_rock, float(values["surface_speed"]), values)))

    @property
    def disturbance_walk(self) -> float:
        """Random-walk intensity of the disturbance [N^2 m^2 / s]: ``(change T0)^2 / time`` (after ``reset``)."""
        return (self.disturbance_change * self.torque_scale) ** 2 / self.disturbance_time

    # -- out-of-sequence fusion of a downhole sample ------------------------------------------------------
    def fuse_telemetry(self, value: float, taken: float, window: float | None = None) -> bool:
        """Fuse a downhole bit-speed mean ``value`` [rad/s] over ``[taken - window, taken]`` [s].

        Rolls back to the buffered posterior at ``taken - window``, augments the state with the
        window integral ``z`` of the bit speed (``z = 0`` there, with no uncertainty), re-runs the
        stored surface cycles to ``taken`` (same inputs, measurements, gate thresholds), updates on
        ``z / window`` (noise ``telemetry_std``, gated at the chi-square quantile with 1 degree of
        freedom), drops ``z`` and re-runs the stored cycles to now, rewriting the buffer.

        Returns
        -------
        bool
            True when the sample was fused; False when it failed the gate or its window is not in
            the buffer (counted in :attr:`counters`).
        """
        if self.em is None or self.t is None:
            raise RuntimeError("EKF.fuse_telemetry before the first update")
        self.counters["telemetry_received"] += 1
        window = self.telemetry_window if window is None else float(window)
        if not (math.isfinite(value) and math.isfinite(taken) and window > 0):
            self.counters["telemetry_rejected"] += 1
            return False
        k_now = self._k
        k_taken = k_now - int(round((self.t - taken) / self.ts))
        k_start = k_taken - int(round(window / self.ts))
        j0 = k_start % self._cap
        if (k_start < 0 or k_now - k_start >= self._cap - 1 or k_taken > k_now
                or not abs(self._bt[j0] - (taken - window)) < 0.5 * self.ts):
            self.counters["telemetry_out_of_buffer"] += 1
            return False
        if self._fun_w is None:
            self._fun_w = BufferedFunction(_ekf_function(self.em, integrate_bit_speed=True))
            Qw = np.zeros((self.n + 1, self.n + 1))
            Qw[:self.n, :self.n] = self.Q
            self._constants(self._fun_w, Qw)
        n = self.n
        x = np.append(self._bx[j0], 0.0)
        P = np.zeros((n + 1, n + 1))
        P[:n, :n] = self._bP[j0]
        for k in range(k_start + 1, k_taken + 1):
            j = k % self._cap
            x, P, _, _, acc = self._cycle(x, P, self._bu[j], self._by[j], self._buse[j], self._bthr[j],
                                          self._binf[j], self._fun_w)
            x[:n] = self._clip(x[:n])
            self._bx[j], self._bP[j], self._bacc[j] = x[:n], P[:n, :n], acc
        # The window-mean update: H = [0 ... 0, 1 / window].
        h = np.zeros(n + 1)
        h[-1] = 1.0 / window
        s = float(h @ P @ h) + self.telemetry_std**2
        predicted = float(h @ x)
        nu = value - predicted
        nis = nu * nu / s
        fused = nis <= self.threshold_telemetry
        self.telemetry_log.append({"taken": taken, "arrived": self.t, "value": value, "predicted": predicted,
                                   "innovation_std": math.sqrt(s), "nis": nis, "fused": bool(fused)})
        if fused:
            K = P @ h / s
            x = x + K * nu
            IKh = np.eye(n + 1) - np.outer(K, h)
            P = IKh @ P @ IKh.T + np.outer(K, K) * self.telemetry_std**2
            P = 0.5 * (P + P.T)
            self.counters["telemetry_fused"] += 1
        else:
            self.counters["telemetry_rejected"] += 1
        x, P = self._clip(x[:n]), P[:n, :n].copy()
        self._bx[k_taken % self._cap], self._bP[k_taken % self._cap] = x, P
        for k in range(k_taken + 1, k_now + 1):
            j = k % self._cap
            x, P, _, _, acc = self._cycle(x, P, self._bu[j], self._by[j], self._buse[j], self._bthr[j], self._binf[j])
            x = self._clip(x)
            self._bx[j], self._bP[j], self._bacc[j] = x, P, acc
        self.x, self.P = x, P
        return bool(fused)

    # -- buffer access (for the MHE) -------------------------------------------------------------------
    @property
    def sample_index(self) -> int:
        """Absolute index of the newest sample (0 at the first update, -1 before)."""
        return self._k

    def buffered(self, k0: int, k1: int) -> dict[str, np.ndarray]:
        """Buffered samples ``k0 .. k1`` (absolute indices, inclusive) as arrays.

        Keys: ``t`` (m,), ``x`` (m, n), ``P`` (m, n, n) the posteriors, and the data of the cycle
        that ended at each sample: ``u`` (m,) [N m], ``y`` (m, 2), ``use`` (m,), ``accepted`` (m,).
        """
        if not (self._k - self._cap < k0 <= k1 <= self._k) or k0 < 0:
            raise IndexError(f"samples {k0}..{k1} are not all in the buffer (newest {self._k}, "
                             f"capacity {self._cap})")
        j = np.arange(k0, k1 + 1) % self._cap
        return {"t": self._bt[j], "x": self._bx[j], "P": self._bP[j], "u": self._bu[j], "y": self._by[j],
                "use": self._buse[j], "accepted": self._bacc[j]}


# ------------------------------------------------------------------------------------------------
# MHE
# ------------------------------------------------------------------------------------------------
_MHE_CACHE: dict = {}


def _mhe_solver(em: EstimatorModel, intervals: int, samples: int, substeps: int, max_iter: int, qpsol: str):
    """The MHE's NLP as a CasADi ``nlpsol`` (sqpmethod with a Gauss-Newton Hessian), cached.

    Decision variables, interval by interval: ``[X_0, W_0, Yh_0, X_1, W_1, Yh_1, ..., X_M]`` -- node
    states (n), additive process noise (n) and the predicted measurements of the interval's
    ``samples`` drive samples (2 each, lifted).  Constraints:
    ``X_(i+1) = F(X_i, u_i) + W_i`` and ``Yh_i = h_i(X_i, u_i)`` (``samples`` drive samples of RK4
    with ``substeps`` steps each and the stored motor torques).  Parameters
    ``[x_bar; vec(C^-1); vec(Y) (2 M m); u (M m); sqrt(weights) (M m); p; 1/sqrt(q_int) (n);
    1/sigma (2); x_scale (n)]`` with ``P_bar = C C'``.  The constraints are scaled: state gaps by
    ``x_scale`` (the arrival prior's standard deviations), prediction gaps by the noise std ``sigma``,
    so the SQP's infeasibility and the acceptance test are in units of the estimate's own uncertainty.

    Lifting the predictions makes the cost ``1/2 |C^-1 (X_0 - x_bar)|^2 + 1/2 sum |W_i / sqrt(q)|^2
    + 1/2 sum w_k |(Y_k - Yh_k) / sigma|^2`` quadratic in the variables: its Hessian is constant and
    *is* the Gauss-Newton Hessian of the least-squares problem (the constraints' curvature is
    dropped), so ``hess_lag`` costs nothing to evaluate.
    """
    key = (id(em), intervals, samples, substeps, max_iter, qpsol)
    if key in _MHE_CACHE:
        return _MHE_CACHE[key]
    n, M, m = em.n, intervals, samples
    x = ca.SX.sym("x", n)
    uu = ca.SX.sym("u", m)
    p = em.p
    xs, ys = x, []
    for j in range(m):
        xs = em.rk4(xs, uu[j], p, em.sample_time, substeps)
        ys.append(em.measure(xs, uu[j], p))
    interval = ca.Function("mhe_interval", [x, uu, p], [xs, ca.vertcat(*ys)])

    x_bar = ca.SX.sym("x_bar", n)
    C_inv = ca.SX.sym("C_inv", n, n)
    Y = ca.SX.sym("Y", 2 * M * m)
    U = ca.SX.sym("U", M * m)
    wgt = ca.SX.sym("sqrt_weight", M * m)
    q_isq = ca.SX.sym("q_isq", n)
    r_isq = ca.SX.sym("r_isq", 2)
    x_scale = ca.SX.sym("x_scale", n)
    par = ca.vertcat(x_bar, ca.vec(C_inv), Y, U, wgt, p, q_isq, r_isq, x_scale)
    # The solver's variables s are scaled: z = offset + scale s, with the nodes X_i = x_bar + x_scale s_X, the
    # noise W_i = x_scale s_W and the predictions Yh_i = Y_i + sigma s_Y, so every variable is O(1) in units of
    # its own uncertainty.  Unscaled, a field basis put a rock factor (std 1e-4) beside a torque (std 1.8 kN m) in
    # one QP: a Hessian condition number of ~1e15, and qrqp failed on 1 % of the solves.
    r_rep = ca.repmat(r_isq, m, 1)
    offset = ca.vertcat(*[v for i in range(M) for v in (x_bar, ca.SX.zeros(n), Y[2 * m * i:2 * m * (i + 1)])],
                        x_bar)
    scale = ca.vertcat(*[v for i in range(M) for v in (x_scale, x_scale, 1.0 / r_rep)], x_scale)
    s = ca.SX.sym("s", offset.numel())
    z = offset + scale * s
    block = 2 * n + 2 * m
    X = [z[i * block:i * block + n] for i in range(M + 1)]
    W = [z[i * block + n:i * block + 2 * n] for i in range(M)]
    Yh = [z[i * block + 2 * n:(i + 1) * block] for i in range(M)]
    res = [C_inv @ (X[0] - x_bar)]
    cons = []
    for i in range(M):
        x_end, y_hat = interval(X[i], U[i * m:(i + 1) * m], p)
        # Scaled constraints: state gaps in units of x_scale, prediction gaps in noise std.
        cons += [(X[i + 1] - x_end - W[i]) / x_scale, r_rep * (Yh[i] - y_hat)]
        res.append(q_isq * W[i])
        res.append(ca.reshape(ca.repmat(wgt[i * m:(i + 1) * m].T, 2, 1), 2 * m, 1) * r_rep
                   * (Y[2 * m * i:2 * m * (i + 1)] - Yh[i]))
    r = ca.vertcat(*res)
    g = ca.vertcat(*cons)
    f = 0.5 * ca.dot(r, r)
    H = ca.hessian(f, s)[0]          # constant in s (it depends on the parameters only): the Gauss-Newton Hessian
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", g.numel())
    hess = ca.Function("nlp_hess_l", [s, par, lam_f, lam_g], [lam_f * H],
                       ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    qp_opts = {"print_iter": False, "print_header": False, "print_info": False} if qpsol == "qrqp" else {}
    opts = {"hess_lag": hess, "qpsol": qpsol, "qpsol_options": qp_opts, "max_iter": max_iter,
            "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
            "error_on_fail": False, "tol_pr": 1e-9, "tol_du": 1e-9, "calc_lam_p": False}
    solver = ca.nlpsol("mhe", "sqpmethod", {"x": s, "p": par, "f": f, "g": g}, opts)
    scaling = ca.Function("mhe_scaling", [par], [offset, scale], ["p"], ["offset", "scale"])
    lbx = -np.inf * np.ones(z.numel())
    ubx = np.inf * np.ones(z.numel())
    rock = [i * block + em.names.index(ROCK_FACTOR) for i in range(M + 1)]
    lbx[rock], ubx[rock] = 0.05, 20.0
    _MHE_CACHE[key] = (solver, lbx, ubx, interval, scaling)
    return _MHE_CACHE[key]


#: Why an MHE solve fell back to the EKF (``MHE.counters["failed_<reason>"]``).
_MHE_FAILURES = ("prior", "non_finite_data", "exception", "non_finite", "gap")


class MHE(Estimator):
    """Moving-horizon estimator of the torsional string and the rock factor (and the bit-torque disturbance when its
    internal EKF carries it: the same augmented model, ``EKF.disturbance``).

    Every ``mhe_every`` drive samples it solves, over the last ``intervals * mhe_every`` drive
    samples (default 40 x 5 x 10 ms = 2 s),

    ``min 1/2 |C^-1 (X_0 - x_bar)|^2 + 1/2 sum_i W_i' Q_int^-1 W_i + 1/2 sum_k w_k (y_k - h(x_k))' R^-1 (y_k - h(x_k))``
    ``s.t. X_(i+1) = F(X_i, u) + W_i``

    by multiple shooting on a decimated grid: one node every ``mhe_every`` drive samples; inside an
    interval RK4 of the same symbolic model as the :class:`EKF` (``substeps`` steps per drive
    sample), driven by the stored motor torque of every drive sample, predicts *every* drive
    sample's measurement (nothing is averaged or subsampled: all 2 x 200 measurements of the
    horizon enter the cost).  ``x_bar`` and ``P_bar = C C'`` (the arrival cost) are the internal
    EKF's posterior at the start of the horizon (the EKF has already fused any downhole sample
    there); ``Q_int = mhe_every Q``; samples the EKF's gate rejected get weight ``w_k = 0``.
    Solver: CasADi ``sqpmethod`` with the Gauss-Newton Hessian (exact and constant, see
    :func:`_mhe_solver`) and ``qrqp``, warm-started from the previous solution shifted by one
    interval, at most ``max_iter`` SQP iterations.

    A state whose process noise is zero (the rock factor held at 1 while the disturbance carries the bit-torque
    error, ``EKF.disturbance``) is not driven by noise: its ``W`` is held at 0 by bounds and left out of the cost.
    (Weighting it by ``1/sqrt(q)`` with ``q`` floored at 1e-300 put 1e300 on the Gauss-Newton Hessian's diagonal:
    the QP step was NaN and every solve on a field basis failed with ``nlp_fg`` NaN warnings.)

    Between solves the estimate is the last MHE solution propagated by the EKF's cycle (predict +
    update with each new measurement) with the EKF's covariance; before the horizon is full, or when
    a solve fails, the estimate is the EKF's.  Every failure is counted by its reason in :attr:`counters`
    (``failed`` in all; ``failed_prior``: the arrival covariance is not positive definite; ``failed_non_finite_data``:
    a non-finite input to the NLP, which is then not called; ``failed_exception``: the solver raised;
    ``failed_non_finite``: a non-finite solution; ``failed_gap``: a shooting gap above ``gap_tolerance``) and
    :attr:`last_failure` says the last one; :meth:`summary` reports them.

    Parameters
    ----------
    intervals : int
        Shooting intervals of the horizon (default 40).
    mhe_every : int
        Drive samples per interval and between solves (default 5).
    substeps : int
        RK4 steps per drive sample inside the MHE (default 2: h = 5 ms; the creeping bit's pole,
        -120 1/s, gives h lambda = -0.6, where RK4's amplification 0.5494 matches exp(-0.6) =
        0.5488; against 64 substeps the bit speed after one sample differs by at most 1.4e-5 rad/s).
    max_iter : int
        SQP iterations per solve (default 2; warm-started, the first Gauss-Newton step does nearly
        all of the work).
    gap_tolerance : float
        Largest scaled constraint violation of an accepted solution (default 0.1: shooting gaps below
        a tenth of the arrival prior's standard deviation, prediction gaps below a tenth of the
        measurement noise).
    ekf : EKF, optional
        The internal EKF (its model, noise and gate settings are the MHE's); default
        ``EKF(string_elements, **ekf_options)``.
    string_elements : int, optional
        N of the design model (the internal EKF's: 1, the fitted pendulum; more, the coarse string); default 1, or
        the given ``ekf``'s.  A value that contradicts the given ``ekf`` raises.
    ekf_options : dict, optional
        Options of the internal :class:`EKF` (e.g. ``{"disturbance": True}``), when ``ekf`` is not given; any
        further keyword (``MHE(string_elements=3, string_friction=True)``) is one of them too.
    qpsol : str
        CasADi QP solver of the SQP (default ``"qrqp"``).
    record : bool
        Keep every returned mean and covariance (:attr:`history`).
    """

    name = "mhe"

    def __init__(self, intervals: int = 40, mhe_every: int = 5, substeps: int = 2, max_iter: int = 2,
                 gap_tolerance: float = 0.1, ekf: EKF | None = None, qpsol: str = "qrqp", record: bool = False,
                 string_elements: int | None = None, ekf_options: dict | None = None, **ekf_kwargs):
        for label, v in (("intervals", intervals), ("mhe_every", mhe_every), ("substeps", substeps),
                         ("max_iter", max_iter)):
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{label} = {v!r}: must be an integer >= 1")
        if not (math.isfinite(gap_tolerance) and gap_tolerance > 0):
            raise ValueError(f"gap_tolerance = {gap_tolerance!r}: must be finite and > 0")
        self.intervals, self.mhe_every, self.substeps, self.max_iter = intervals, mhe_every, substeps, max_iter
        self.gap_tolerance, self.qpsol = float(gap_tolerance), qpsol
        # Further keywords are the EKF's (``string_friction``, ``disturbance``, ...): a strategy file's
        # ``estimator_options`` then read the same for ``ekf`` and ``mhe``.
        ekf_options = {**(ekf_options or {}), **ekf_kwargs}
        if ekf is not None:
            if ekf_options:
                raise ValueError("give the internal EKF or its options (ekf_options), not both")
            if string_elements is not None and string_elements != ekf.string_elements:
                raise ValueError(f"string_elements = {string_elements!r} contradicts the given EKF's "
                                 f"{ekf.string_elements}: the MHE runs its EKF's model")
            self.ekf = ekf
        else:
            self.ekf = EKF(string_elements=1 if string_elements is None else string_elements, **(ekf_options or {}))
        self.string_elements = self.ekf.string_elements
        self.record = record
        self.history: dict[str, list] = {"t": [], "mean": [], "covariance": []}

    @property
    def horizon(self) -> float | None:
        """Horizon length [s] (after ``reset``)."""
        ts = getattr(self.ekf, "ts", None)
        return None if ts is None else self.intervals * self.mhe_every * ts

    def declare(self, basis: DesignBasis, bit_rock: str = "tucker-wang") -> DesignModel:
        """The design model: its internal EKF's (:meth:`EKF.declare`)."""
        return self.ekf.declare(basis, bit_rock)

    def reset(self, context: ControlContext) -> None:
        self.ekf.reset(context)
        ekf = self.ekf
        self.design_model = ekf.design_model
        samples = self.intervals * self.mhe_every
        if ekf._cap < samples + 2:
            raise ValueError(f"the EKF's buffer ({ekf.buffer_time:g} s) is shorter than the horizon "
                             f"({samples * ekf.ts:g} s)")
        self.names = ekf.names
        self.solver, lbx, ubx, self._interval, self._scaling = _mhe_solver(
            ekf.em, self.intervals, self.mhe_every, self.substeps, self.max_iter, self.qpsol)
        # A state without process noise (q = 0: the held rock factor) keeps W = 0 by bounds and has no cost term.
        q = np.diag(ekf.Q) * self.mhe_every
        held = ~(q > 0)
        self._q_isq = np.where(held, 0.0, 1.0 / np.sqrt(np.where(held, 1.0, q)))
        self.lbx, self.ubx = lbx.copy(), ubx.copy()
        block = 2 * ekf.n + 2 * self.mhe_every
        w_held = (np.arange(self.intervals)[:, None] * block + ekf.n + np.flatnonzero(held)[None, :]).ravel()
        self.lbx[w_held] = self.ubx[w_held] = 0.0
        self._r_isq = 1.0 / np.sqrt(np.diag(ekf.R))
        self._z = None
        self._lam_g = None
        self.x, self.P = ekf.x.copy(), ekf.P.copy()
        self._have_solution = False
        self.counters = {"solves": 0, "failed": 0, "skipped_before_horizon": 0, "iterations": 0,
                         "max_iter_reached": 0, **{f"failed_{r}": 0 for r in _MHE_FAILURES}}
        self.solve_times: list[float] = []          # wall [s]: what the real-time budget sees
        self.solve_cpu_times: list[float] = []      # this process's CPU [s]: the solve's own work on a shared machine
        self.last_status = ""
        self.last_failure = ""
        self.history = {"t": [], "mean": [], "covariance": []}

    def update(self, t: float, measurement: Measurement) -> Estimate:
        """Run the internal EKF on the sample, solve the MHE when due, return the estimate at ``t``."""
        ekf = self.ekf
        ekf.update(t, measurement)
        k = ekf.sample_index
        samples = self.intervals * self.mhe_every
        if k % self.mhe_every == 0 and k > 0:
            if k < samples:
                self.counters["skipped_before_horizon"] += 1
                self.x, self.P = ekf.x.copy(), ekf.P.copy()
            else:
                x = self._solve(k)
                if isinstance(x, str):
                    self.counters["failed"] += 1
                    self.counters[f"failed_{x}"] += 1
                    self.last_failure = f"t = {t:.2f} s: {x} ({self.last_status})"
                    self.x, self.P = ekf.x.copy(), ekf.P.copy()
                    self._have_solution = False
                else:
                    self.x, self.P = x, ekf.P.copy()
                    self._have_solution = True
        elif self._have_solution:
            d = ekf.buffered(k, k)
            thr = ekf.threshold if ekf.consistent else math.inf
            x, P, _, _, _ = ekf._cycle(self.x, self.P, d["u"][0], d["y"][0], d["use"][0], thr)
            self.x, self.P = ekf._clip(x), P
        else:
            self.x, self.P = ekf.x.copy(), ekf.P.copy()
        est = Estimate(t, self.names, self.x.copy(), self.P.copy(), ekf.em.nx, ekf.consistent)
        if self.record:
            self.history["t"].append(t)
            self.history["mean"].append(est.mean)
            self.history["covariance"].append(est.covariance)
        return est

    def summary(self) -> dict:
        """The run's solves, fallbacks by reason and solve times [s] (median, 95th percentile, max), JSON-ready."""
        def stats(times):
            t = np.asarray(times, float)
            return tuple(float(v) for v in np.percentile(t, [50, 95, 100])) if t.size else (None,) * 3

        median, p95, worst = stats(getattr(self, "solve_times", []))
        cpu_median, cpu_p95, cpu_max = stats(getattr(self, "solve_cpu_times", []))
        return {"estimator": self.name, "string_elements": self.string_elements,
                "names": list(getattr(self, "names", ())), "counters": dict(getattr(self, "counters", {})),
                "last_failure": getattr(self, "last_failure", ""), "solve_time_median_s": median,
                "solve_time_p95_s": p95, "solve_time_max_s": worst, "solve_cpu_time_median_s": cpu_median,
                "solve_cpu_time_p95_s": cpu_p95, "solve_cpu_time_max_s": cpu_max,
                "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                "ekf": self.ekf.summary()}

    def _solve(self, k: int) -> np.ndarray | str:
        """The estimate at sample ``k`` from one MHE solve, or the failure's reason (one of ``_MHE_FAILURES``)."""
        ekf, n, M, m = self.ekf, self.ekf.n, self.intervals, self.mhe_every
        k0 = k - M * m
        d = ekf.buffered(k0, k)
        x_bar, P_bar = d["x"][0], d["P"][0]
        try:
            C_inv = np.linalg.inv(np.linalg.cholesky(0.5 * (P_bar + P_bar.T)))
        except np.linalg.LinAlgError:
            self.last_status = "the arrival covariance is not positive definite"
            return "prior"
        wgt = (d["use"][1:] * d["accepted"][1:]).astype(float)
        Y = d["y"][1:]
        x_scale = np.sqrt(np.maximum(np.diag(P_bar), 1e-12))
        par = np.concatenate([x_bar, C_inv.ravel(order="F"), Y.ravel(), d["u"][1:], wgt, ekf.p,
                              self._q_isq, self._r_isq, x_scale])
        if not np.all(np.isfinite(par)):
            # Never hand the NLP a NaN: CasADi would only warn (nlp_fg) and return a NaN iterate.
            self.last_status = "non-finite arrival prior, data or weights"
            self._z = None
            return "non_finite_data"
        U = d["u"][1:].reshape(M, m)
        if self._z is None:
            # Cold start: the model's open-loop prediction from the arrival prior (feasible, W = 0).
            nodes, parts = [x_bar], []
            for i in range(M):
                x_end, y_hat = self._interval(nodes[-1], U[i], ekf.p)
                parts.append(np.concatenate([nodes[-1], np.zeros(n), np.asarray(y_hat).ravel()]))
                nodes.append(np.asarray(x_end).ravel())
            z0 = np.concatenate(parts + [nodes[-1]])
            lam0 = np.zeros(M * (n + 2 * m))
        else:
            # Warm start: shift by one interval (X_i, W_i, Yh_i <- X_(i+1), W_(i+1), Yh_(i+1)) and
            # extend by the model's prediction from the old last node (feasible, W = 0).
            block = 2 * n + 2 * m
            x_end, y_hat = self._interval(self._z[-n:], U[-1], ekf.p)
            z0 = np.concatenate([self._z[block:], np.zeros(n), np.asarray(y_hat).ravel(), np.asarray(x_end).ravel()])
            lam0 = np.concatenate([self._lam_g[n + 2 * m:], np.zeros(n + 2 * m)])
        off, scl = (np.asarray(v).ravel() for v in self._scaling(par))
        # Bounds in the solver's scaled variables (the scales are positive; held noise stays at 0).
        lbs, ubs = (self.lbx - off) / scl, (self.ubx - off) / scl
        t0, c0 = _time.perf_counter(), _time.process_time()
        try:
            sol = self.solver(x0=(z0 - off) / scl, p=par, lbx=lbs, ubx=ubs, lbg=0.0, ubg=0.0, lam_g0=lam0)
        except RuntimeError as err:
            self.last_status = str(err)
            self._z = None
            return "exception"
        finally:
            self.solve_times.append(_time.perf_counter() - t0)
            self.solve_cpu_times.append(_time.process_time() - c0)
        stats = self.solver.stats()
        self.counters["solves"] += 1
        self.counters["iterations"] += int(stats.get("iter_count", 0))
        self.last_status = stats.get("return_status", "")
        self.counters["max_iter_reached"] += self.last_status == "Maximum_Iterations_Exceeded"
        z = off + scl * np.asarray(sol["x"]).ravel()
        g = np.asarray(sol["g"]).ravel()
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(g))):
            self._z = None
            return "non_finite"
        if not np.max(np.abs(g), initial=0.0) < self.gap_tolerance:
            self._z = None
            return "gap"
        self._z, self._lam_g = z, np.asarray(sol["lam_g"]).ravel()
        return ekf._clip(z[-n:].copy())


# ------------------------------------------------------------------------------------------------
# Scoring against the truth
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EstimationErrors:
    """Estimation errors of one closed-loop run against the plant's truth.

    Attributes
    ----------
    time : ndarray, shape (n,)
        Sample times [s].
    names : tuple of str
        Estimated quantities (the estimate's names).
    truth, error : ndarray, shape (n, ne)
        The truth of every estimated quantity and ``estimate - truth`` (SI units).
    nees : ndarray, shape (n,)
        ``e' P^-1 e`` per sample (full covariance when given, else the logged standard deviations:
        ``diagonal`` is then True).
    diagonal : bool
    after : float
        Start of the scoring window [s].
    bit_speed_rms : float
        RMS bit-speed error after ``after`` [rad/s].
    mean_bit_speed : float
        Mean true bit speed after ``after`` [rad/s].
    """

    time: np.ndarray
    names: tuple[str, ...]
    truth: np.ndarray
    error: np.ndarray
    nees: np.ndarray
    diagonal: bool
    after: float
    bit_speed_rms: float
    mean_bit_speed: float

    @property
    def relative_bit_speed_rms(self) -> float:
        """``bit_speed_rms / mean_bit_speed`` (dimensionless)."""
        return self.bit_speed_rms / self.mean_bit_speed

    def rms(self, name: str, after: float | None = None) -> float:
        """RMS error of ``name`` after ``after`` [s] (default: the scoring window)."""
        mask = self.time >= (self.after if after is None else after)
        return float(np.sqrt(np.mean(self.error[mask, self.names.index(name)] ** 2)))

    def nees_band(self, probability: float = 0.95) -> tuple[float, float]:
        """The two-sided ``probability`` chi-square band of the NEES (``ne`` degrees of freedom)."""
        a = 0.5 * (1.0 - probability)
        return float(chi2.ppf(a, len(self.names))), float(chi2.ppf(1.0 - a, len(self.names)))

    def nees_fractions(self, probability: float = 0.95, after: float | None = None) -> dict[str, float]:
        """Fractions of samples after ``after`` [s] below, inside and above :meth:`nees_band`."""
        lo, hi = self.nees_band(probability)
        v = self.nees[self.time >= (self.after if after is None else after)]
        return {"below": float(np.mean(v < lo)), "inside": float(np.mean((v >= lo) & (v <= hi))),
                "above": float(np.mean(v > hi)), "mean": float(np.mean(v)), "band": (lo, hi)}


def rock_factor_truth(result: ClosedLoopResult) -> np.ndarray:
    """The true rock factor ``b0(t_k) / b0_nominal`` per sample, from the run's parameter events, shape (n,).

    The runner applies an event at the first sample ``t_k >= t_event`` (for the interval that starts
    there).  ``b0_nominal`` is the design basis' b0, the estimators' reference (``meta["design_b0"]``; a log
    written before it was recorded: the plant's at ``t = 0``): a truth drawn with another b0 starts at a rock
    factor != 1.
    """
    b0_design = float(result.meta.get("design_b0", result.plant.parameters["b0"]))
    b0_0 = float(result.plant.parameters["b0"])
    # With events the result's plant parameters are those at t = 0 (toolbox/closed_loop.py).
    events = sorted(result.meta.get("events", []), key=lambda e: e["t"])
    rock = np.full(result.n, b0_0 / b0_design)
    b0 = b0_0
    ts = float(result.meta.get("drive_sample_time", result.time[1] - result.time[0] if result.n > 1 else 1.0))
    for ev in events:
        if "b0" in ev["changes"]:
            b0 = float(ev["changes"]["b0"])
            rock[result.time >= ev["t"] - 1e-9 * ts] = b0 / b0_design
    return rock


def estimate_errors(result: ClosedLoopResult, after: float = 20.0, covariances=None,
                    rock_truth: np.ndarray | None = None,
                    disturbance_truth: np.ndarray | float = 0.0) -> EstimationErrors:
    """Score an estimator's run against the truth.

    Parameters
    ----------
    result : ClosedLoopResult
        A run with an estimator; its estimate names must be plant signals (``top_drive_speed``,
        ``twist`` -- the plant's total twist for any N --, ``bit_speed``, ...) or ``rock_factor``.
    after : float
        Start of the scoring window for the RMS error [s].
    covariances : ndarray (n, ne, ne), estimator or None
        Full covariances per sample, or an estimator whose ``history["covariance"]`` holds them
        (``record=True``).  The result itself logs only standard deviations; without covariances
        the NEES uses them (a diagonal NEES, flagged).
    rock_truth : ndarray, shape (n,), optional
        The true rock factor; default :func:`rock_factor_truth`.
    disturbance_truth : ndarray (n,) or float
        The true extra torque on the bit [N m] (``bit_torque_disturbance``); default 0, the plants' (none has
        the builder's disturbance input unless a test adds it).  On a plant richer than the design model
        the estimate stands for the model error (friction, drag), which has no truth: its "error" is then
        the estimate itself.

    Returns
    -------
    EstimationErrors
    """
    names = tuple(result.estimate_names)
    if not names:
        raise ValueError("the run has no estimator")
    n = result.n
    truth = np.empty((n, len(names)))
    for i, name in enumerate(names):
        if name == ROCK_FACTOR:
            truth[:, i] = rock_factor_truth(result) if rock_truth is None else np.asarray(rock_truth, float)[:n]
        elif name == DISTURBANCE:
            truth[:, i] = np.broadcast_to(np.asarray(disturbance_truth, float), (n,))
        else:
            truth[:, i] = result[name]
    error = result.estimates - truth
    if covariances is not None and hasattr(covariances, "history"):
        covariances = covariances.history["covariance"]
    if covariances is not None and len(covariances):
        P = np.asarray(covariances, float)[:n]
        if len(P) != n:
            raise ValueError(f"{len(P)} covariances for {n} samples")
        nees = np.einsum("ki,ki->k", error, np.linalg.solve(P, error[..., None])[..., 0])
        diagonal = False
    else:
        nees = np.sum((error / result.estimate_std) ** 2, axis=1)
        diagonal = True
    mask = result.time >= after
    bit = names.index("bit_speed")
    return EstimationErrors(time=result.time, names=names, truth=truth, error=error, nees=nees, diagonal=diagonal,
                            after=float(after), bit_speed_rms=float(np.sqrt(np.mean(error[mask, bit] ** 2))),
                            mean_bit_speed=float(np.mean(truth[mask, bit])))
