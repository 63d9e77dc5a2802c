"""Nonlinear MPC on the top drive's speed reference and the oscillator's flow (issue 8).

:class:`NMPCController` drives ``("speed_reference", "flow")`` (``nmpc``); with ``drive_flow=False``
it drives only ``("speed_reference",)`` and predicts with the flow the runner holds (``nmpc-speed``),
to measure what the flow channel adds.  Every weight and limit is a named field of
:class:`NMPCSettings`; docs/mpc.md gives the formulation, the defaults' reasons and the measurements.

Formulation (multiple shooting, ``N = horizon / Ts`` intervals of the controller sample ``Ts``):

* prediction model: :mod:`controllers.prediction` -- ``build_model`` with the torsional string, the top
  drive with its inertia and PI speed loop, and the oscillator through the tabulated averaged law;
  the augmented state carries the speed reference ``r`` and the flow ``q``; the inputs are their rates
  ``r'``, ``q'`` (held over an interval: the rig's rate limiters make ramps) and the slack ``s`` of the
  bit-speed floor; RK4 with enough substeps for the stiffest eigenvalue.
* the first ``d`` intervals (``d`` = computation delay in controller samples, 1 by default) are fixed:
  the commands already sent act there (the controller mirrors the rig's rate limiters to know them).
  The command sent now is the reference and flow at the end of interval ``d``.
* constraints: motor-torque demand of the speed loop within the limit (from the first node the plan
  can still change, ``d + 1``); reference within the driller's window (relaxed to what the rate limit
  can reach, e.g. at start-up from rest) and its rate limit; flow within the pump's range (and an
  optional hole-cleaning floor), its rate limit, and the standpipe pressure under the pump's rating;
  bit speed above a floor, soft, with an exact (L1) penalty on the slack.
* cost, per second of the horizon: bit-speed (and top-drive speed) tracking of the driller's target, a
  stick-slip term ``(w_bit - w_td)^2``, the pump's hydraulic power ``q p(q)`` (plus a small linear flow
  term), input moves ``r'^2``, ``q'^2``, the floor's slack, and a terminal tracking term.

Solvers: ``ipopt`` (the reference, converged, warm-started primal-dual), ``rti`` (real-time iterations:
one SQP step of CasADi's ``sqpmethod`` per sample with a structure-exploiting QP: ``hpipm`` (default),
``qrqp`` or ``osqp``, Gauss-Newton Hessian), ``sqp`` (the same SQP run to convergence), ``fatrop``
(structure detection ``auto``).  Each step reports its solver status and time; a failure, a time-out
(default budget one controller sample), an inconsistent or missing estimate or a non-finite result falls
back to the SoftSpeed-like PI for that step (:class:`SoftSpeedFallback`), counted and logged.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolbox.design_basis import DesignBasis
from toolbox.design_model import DesignModel, design_model
from toolbox.rig import DiscretePI, rate_limit

from .base import Command, ControlContext, Controller, Estimate, Measurement
from .baselines import ztorque_controller
from .prediction import (DISTURBANCE_ESTIMATE, FRICTION_SCALE_ESTIMATE, PredictionModel, PressureTable, TableGrid,
                         BufferedFunction, build_prediction_model, compiled, compiler_available)
from .speed_control import softspeed_tuning

__all__ = ["NMPCSettings", "NMPCController", "SoftSpeedFallback", "StepRecord", "nmpc_controller",
           "nmpc_speed_controller", "SOLVERS", "QP_SOLVERS", "RPM"]

logger = logging.getLogger(__name__)

#: One revolution per minute in rad/s.
RPM = 2.0 * math.pi / 60.0

SOLVERS = ("ipopt", "rti", "sqp", "fatrop")

#: A commanded flow within this distance of the pump's bounds [m^3/s] (0.1 L/s, below a pump's resolution) is put
#: on the bound: an interior point (IPOPT, fatrop) ends 0.01-0.08 L/s inside its bounds.
FLOW_SNAP = 1e-4
QP_SOLVERS = ("qrqp", "osqp", "hpipm")

#: The clocks a solve's budget can be measured on (``NMPCSettings.budget_clock``): the process's CPU time or the wall.
CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}
#: IPOPT's return status when it stopped at its time limit, per clock.
_IPOPT_TIME_OUT = {"cpu": "Maximum_CpuTime_Exceeded", "wall": "Maximum_WallTime_Exceeded"}


#: The NMPC's start-up laws (NMPCSettings.startup).
STARTUP_LAWS = ("ztorque", "none")


@dataclass(frozen=True)
class NMPCSettings:
    """Every tuning knob of the NMPC, with its unit and its default's reason.

    Cost (per second of the horizon; the sum over the nodes is multiplied by the sample time ``Ts``)::

        J = sum_k Ts [ tracking_weight (w_bit - w_target)^2 + stick_slip_weight (w_bit - w_td)^2
                       + top_drive_tracking_weight (w_td - w_target)^2
                       + power_weight q p(q) + flow_weight q + reference_rate_weight r'^2 + flow_rate_weight q'^2
                       + floor_penalty s ]
            + terminal_weight [(w_bit - w_target)^2 + (w_td - w_target)^2]  at the last node

    Attributes
    ----------
    horizon : float
        Prediction horizon [s].  4 s: half the stick-slip period (8.2 s); 2 s failed, 3-4 s worked
        (shared/notes/speed-and-casadi.md).  Must be >= 4 s (issue 8).
    solver : {"ipopt", "rti", "sqp", "fatrop"}
        ``ipopt``: the reference.  ``rti``: one SQP iteration per sample (real-time iteration).
        ``sqp``: SQP to convergence.  ``fatrop``: the structure-exploiting interior point.
    qpsol : {"hpipm", "qrqp", "osqp"}
        QP solver of ``rti`` and ``sqp``.  ``hpipm`` (default): structure-exploiting interior point,
        3-5 ms per RTI step and never above 70 ms on the grid.  ``qrqp`` (active set) is as fast on easy
        steps but took 130-260 ms per QP after a slip at 300 kN (time-outs); ``osqp`` (ADMM) needs
        ~1000 iterations for the 1e-6 accuracy the gaps need (8 ms median, time-outs at start-up).
    hessian : {"gauss-newton", "exact"}
        Lagrangian Hessian: ``gauss-newton`` (default; the least-squares cost's ``2 J_R' J_R`` plus the exact
        Hessian of the pump's power -- constant in the states, so nearly free, and positive semi-definite as
        the QP solvers need) or ``exact`` (the dynamics' curvature included: 4 ms per evaluation, for
        ``ipopt``/``fatrop`` only).  CasADi's fatrop interface takes no Hessian function: fatrop always
        uses the exact Hessian.
    max_iter : int
        Iteration limit of ``ipopt``, ``sqp`` and ``fatrop`` (default 100), and of the first ``rti`` solve.
    tolerance : float
        Convergence tolerance of ``ipopt``/``fatrop``/``sqp`` (default 1e-6, on the scaled NLP).
    time_budget : float or None
        Budget of one solve [s] on the ``budget_clock``; ``None``: one controller sample.  A slower solve is a
        time-out and falls back (its command would arrive too late on a rig).
    budget_clock : {"cpu", "wall"}
        The clock the budget is measured on.  ``cpu`` (default): the process's CPU time
        (``time.process_time``; IPOPT's ``max_cpu_time``) -- what the solve costs on a dedicated core, the same
        whatever else runs on the machine, so a simulated benchmark's verdicts do not change with the load (on
        the shared 2-core machine wall-time budgets gave 893 time-outs from load alone in one study,
        docs/robustness.md).  ``wall``: elapsed time (``time.perf_counter``; IPOPT's ``max_wall_time``) -- the
        real deadline of a rig or a hardware-in-the-loop run, where the controller has its core.  The CPU time
        sums the process's threads: with a multi-threaded linear solver or BLAS it exceeds the wall time of a
        dedicated multi-core machine (the solvers here -- MUMPS sequential, HPIPM, qrqp, OSQP -- run on one thread).
    substeps : int or None
        RK4 substeps per shooting interval; ``None``: enough for ``h |lambda_max| <= 2.5`` at
        ``stiffness_rock_factor`` (the bit-rock law near zero speed is the stiff part).
    stiffness_rock_factor : float
        Rock factor [-] at which the substeps are sized (default 1.5: 50 % above nominal).
    hold_excess : bool
        Hold the oscillator's tabulated excess torque over each shooting interval (default ``True``; the plain
        law stays exact in every RK4 stage): 30x cheaper derivatives, and 0.06 rad/s at most on a 4 s bit-speed
        prediction from 0.5 rad/s with the 100x tool (1e-5 rad/s at 12.57 rad/s).  ``False``: the
        tabulated model at every stage.
    string_elements : int
        N of the prediction model's string (default 1, the paper's pendulum).
    string_friction : bool
        The prediction model carries the basis string's along-string contact friction on its nodes
        (:func:`toolbox.design_model.design_model`'s ``friction``; default ``False``: measured worse on
        ``field-deviated-5km``, docs/robustness.md).
    speed_window : (float, float)
        The driller's window of the speed reference [rad/s] (default 30-200 rpm).
    bit_speed_floor : float
        Soft lower bound of the bit speed [rad/s] (default 1 rad/s, ten times the stick threshold).
    startup : {"ztorque", "none"}
        The law that drives the reference from rest until the first slip after break-out is over
        (docs/whirl.md, "The NMPC's start").  ``ztorque`` (default): the Z-Torque-like law of the pendulum
        (:func:`controllers.baselines.ztorque_controller`, surface torque only), until the first slip is over: on
        a consistent estimate, the estimated bit speed has passed half the set point and then come back down
        through the set point or stayed within 10 % of it for ``startup_settle``.  The break-out is where the
        EKF lags (0.5 s at 220 kN / 80 rpm) and goes inconsistent; the NMPC's own start there let the first slip
        peak at 22 rad/s, 90 % of the BHA's lateral critical speed (25 rad/s), and threw it onto the wall at
        80-150 rpm; the Z-Torque start winds the string slowly and absorbs the slip (peak 18-19 rad/s at
        120 rpm, off the wall).  ``none``: the NMPC from the first step.
    startup_settle : float
        [s], default 2: how long the estimated bit speed stays within 10 % of the set point before the hand-over.
    startup_abort_margin : float or None
        [-], default 0.03: the start-up is abandoned (the NMPC takes over at once) when the string holds more
        torque than the design basis can before break-out: the spring torque read at the surface (the surface
        torque less the design damping times the top-drive speed; the bit is stuck) above ``1 + margin``
        times the design's break-out torque (``W b0`` times the rock law's peak) for 0.5 s.  A harder rock or
        a heavier WOB than designed releases more twist at break-out, the first slip passes the wall speed
        whatever the wind-up (measured: b0 x1.23, 250-300 kN against a 220 kN design), and the slow start
        then only postpones the roll past the telemetry's next word.  ``None``: never abandoned.
    startup_timeout : float
        [s], default 60: the NMPC takes over at this time whatever the bit does.  The Z-Torque law winds the
        string at about 1/8 of the set point (the top drive ``w_set / (1 + k tau / Z)`` while the torque ramps):
        the pendulum breaks out after ~21 s at 150 rpm and ~52 s at 60 rpm at 220 kN.
    min_flow : float or None
        Smallest admissible flow [m^3/s] (hole cleaning); ``None``: the pump's ``minimum_flow``.
    tracking_weight : float
        [1/((rad/s)^2 s)], default 1: the driller's target.
    stick_slip_weight : float
        [1/((rad/s)^2 s)], default 0.5: the string's torsional motion ``w_bit - w_td``.  Half the
        tracking weight: while the bit is stuck the term is smallest with the top drive slow, so a
        larger weight parks the top drive at the window's low end and winds the string slowly (2
        kept stick-slip at 250 kN @ 60 rpm and 300 kN @ 100 rpm where 0.5 did not).
    top_drive_tracking_weight : float
        [1/((rad/s)^2 s)], default 1: the top drive towards the target too.  Without it the plan parks
        the top drive at the window's low end while the bit is stuck at start-up (the stick-slip term
        prefers it there and the break-out lies beyond the horizon): the string winds slowly and the
        severe case settles after 23 s instead of 17 s.
    power_weight : float
        [1/(W s)], default 1e-6: 540 kW (30 L/s at 18 MPa) costs as much as a 0.73 rad/s speed error.
    flow_weight : float
        [1/((m^3/s) s)], default 1: a linear cost of the flow (1 L/s costs 1e-3 per second, against the
        power's 0.54 per second at 30 L/s).  The hydraulic power ``q p(q) ~ k q^3`` is flat near zero flow,
        where the solvers left the flow wandering at 0.5-0.9 L/s; this term makes the cheapest admissible
        flow a definite optimum.
    reference_rate_weight : float
        [1/((rad/s^2)^2 s)], default 0.05: a 2 rad/s^2 ramp costs as much as a 0.45 rad/s error.
    flow_rate_weight : float
        [1/((m^3/s^2)^2 s)], default 1: 1 L/s per s costs 1e-6 per second, far below the pump power's
        0.04 per second and L/s at 25 L/s, so the pump's rate limit, not this weight, sets how fast the
        flow moves to its cheapest value.
    floor_penalty : float
        Exact-penalty weight of the floor's slack [1/(rad/s s)], default 100 (above the floor's multiplier:
        the tracking gradient ``2 tracking_weight |w - w_target|`` stays below it up to 50 rad/s).
    terminal_weight : float
        [1/(rad/s)^2], default 10: tracking of the bit and top-drive speeds at the horizon's end, as
        much as 10 s of tracking beyond it.  The 4 s horizon ends mid-cycle (the period is ~8 s); with
        1 the plan let 250 kN @ 80 rpm and 300 kN @ 100 rpm fall into stick-slip, with 10 not.
    """

    horizon: float = 4.0
    solver: str = "ipopt"
    qpsol: str = "hpipm"
    hessian: str = "gauss-newton"
    max_iter: int = 100
    tolerance: float = 1e-6
    time_budget: float | None = None
    budget_clock: str = "cpu"
    substeps: int | None = None
    stiffness_rock_factor: float = 1.5
    hold_excess: bool = True
    string_elements: int = 1
    string_friction: bool = False
    speed_window: tuple[float, float] = (30.0 * RPM, 200.0 * RPM)
    bit_speed_floor: float = 1.0
    startup: str = "ztorque"
    startup_settle: float = 2.0
    startup_timeout: float = 60.0
    startup_abort_margin: float | None = 0.03
    min_flow: float | None = None
    tracking_weight: float = 1.0
    stick_slip_weight: float = 0.5
    top_drive_tracking_weight: float = 1.0
    power_weight: float = 1e-6
    flow_weight: float = 1.0
    reference_rate_weight: float = 0.05
    flow_rate_weight: float = 1.0
    floor_penalty: float = 100.0
    terminal_weight: float = 10.0

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver = {self.solver!r}: must be one of {', '.join(SOLVERS)}")
        if self.hessian not in ("gauss-newton", "exact"):
            raise ValueError(f"hessian = {self.hessian!r}: must be 'gauss-newton' or 'exact'")
        if self.hessian == "exact" and self.solver in ("rti", "sqp"):
            raise ValueError("the QP-based solvers need a positive semi-definite Hessian: hessian = 'gauss-newton'")
        if self.qpsol not in QP_SOLVERS:
            raise ValueError(f"qpsol = {self.qpsol!r}: must be one of {', '.join(QP_SOLVERS)}")
        if not (math.isfinite(self.horizon) and self.horizon >= 4.0 - 1e-9):
            raise ValueError(f"horizon = {self.horizon!r} s: must be >= 4 s (a 2 s horizon does not remove "
                             "stick-slip with its ~8 s period)")
        lo, hi = self.speed_window
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise ValueError(f"speed_window = {self.speed_window!r} rad/s: need 0 <= low < high")
        for name in ("tracking_weight", "stick_slip_weight", "top_drive_tracking_weight", "power_weight", "flow_weight",
                     "reference_rate_weight",
                     "flow_rate_weight", "floor_penalty", "terminal_weight", "bit_speed_floor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} = {v!r}: must be finite and >= 0")
        if self.startup not in STARTUP_LAWS:
            raise ValueError(f"startup = {self.startup!r}: must be one of {', '.join(STARTUP_LAWS)}")
        for name in ("startup_settle", "startup_timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} = {v!r} s: must be finite and >= 0")
        m = self.startup_abort_margin
        if m is not None and not (math.isfinite(m) and m >= 0):
            raise ValueError(f"startup_abort_margin = {m!r}: must be finite and >= 0, or None")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"max_iter = {self.max_iter!r}: must be an integer >= 1")
        if self.substeps is not None and not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps = {self.substeps!r}: must be None or an integer >= 1")
        if self.budget_clock not in CLOCKS:
            raise ValueError(f"budget_clock = {self.budget_clock!r}: must be one of {', '.join(CLOCKS)}")
        if self.string_friction not in (True, False):
            raise ValueError(f"string_friction = {self.string_friction!r}: must be true or false")
        if self.time_budget is not None and not (math.isfinite(self.time_budget) and self.time_budget > 0):
            raise ValueError(f"time_budget = {self.time_budget!r} s: must be None or finite and > 0")
        if self.min_flow is not None and not (math.isfinite(self.min_flow) and self.min_flow >= 0):
            raise ValueError(f"min_flow = {self.min_flow!r} m^3/s: must be None or finite and >= 0")
        if not (math.isfinite(self.stiffness_rock_factor) and self.stiffness_rock_factor > 0):
            raise ValueError(f"stiffness_rock_factor = {self.stiffness_rock_factor!r}: must be finite and > 0")


@dataclass(frozen=True)
class StepRecord:
    """One controller step.

    Attributes
    ----------
    t : float
        Time [s].
    status : str
        ``"ok"`` or ``"fallback"``.
    solver_status : str
        The solver's return status (or why it did not run).
    solve_time : float
        Time of the solve [s] on the budget's clock (NaN when it did not run).
    iterations : int
        Solver iterations (-1 when it did not run).
    reason : str
        Why the step fell back (empty when ok).
    clock : str
        The budget's clock, ``"cpu"`` or ``"wall"`` (:attr:`NMPCSettings.budget_clock`).
    wall_time : float
        Wall time of the solve [s] (NaN when it did not run), whatever the clock.
    """

    t: float
    status: str
    solver_status: str
    solve_time: float
    iterations: int
    reason: str = ""
    clock: str = "cpu"
    wall_time: float = math.nan


# ------------------------------------------------------------------------------------------------
# Fallback
# ------------------------------------------------------------------------------------------------
class SoftSpeedFallback:
    """The SoftSpeed-like PI of :func:`controllers.speed_control.softspeed_tuning`, realised through the speed reference.

    The baseline (``controllers.baselines.softspeed_controller``) commands the motor torque; the NMPC drives
    the speed reference into the drive's stiff loop.  The fallback therefore runs the same PI on a *virtual*
    top drive: the PI's torque ``T = kp (w_set - w) + I`` and the measured string torque ``T_s`` accelerate
    the top drive's inertia, and the reference is where that top drive will be when the command takes
    effect: ``r = w + (1 + d) Ts (T - T_s) / J_td``.  The stiff loop (bandwidth ~34 rad/s) follows it, so the
    top drive behaves as under the soft PI.  Bumpless: while the NMPC runs, the PI's integral tracks the
    drive's torque (``I = T_motor - kp e``), so a fallback starts from the torque in force.

    Parameters
    ----------
    context : ControlContext
    delay_steps : int
        Controller samples from a step to its command taking effect.
    window : (float, float)
        The driller's window [rad/s] (the reference is clipped to it once the top drive is inside).
    """

    def __init__(self, context: ControlContext, delay_steps: int, window: tuple[float, float]):
        params = context.params
        self.tuning = _softspeed(params)
        self.sample_time = context.sample_time
        self.delay_steps = int(delay_steps)
        self.inertia = params["top_drive_inertia"]
        self.window = window
        self.max_reference = context.rig.drive.max_speed_reference
        self.pi = DiscretePI(self.tuning.kp, self.tuning.ki, params["motor_torque_limit"], context.sample_time, 0.1)

    def track(self, setpoint: float, measurement: Measurement) -> None:
        """Keep the PI's integral on the torque in force (bumpless transfer)."""
        self.pi.integral = measurement.motor_torque - self.tuning.kp * (setpoint - measurement.top_drive_speed)

    def command(self, setpoint: float, measurement: Measurement) -> float:
        """The speed reference [rad/s] of one fallback step."""
        torque, _ = self.pi.step(setpoint - measurement.top_drive_speed)
        w = measurement.top_drive_speed
        ref = w + (1 + self.delay_steps) * self.sample_time * (torque - measurement.surface_torque) / self.inertia
        lo, hi = self.window
        if w >= lo:
            ref = max(ref, lo)
        return float(min(max(ref, 0.0), hi, self.max_reference))


_SOFTSPEED_CACHE: dict = {}


def _softspeed(params):
    key = tuple(sorted(params.as_dict().items()))
    if key not in _SOFTSPEED_CACHE:
        _SOFTSPEED_CACHE[key] = softspeed_tuning(params)
    return _SOFTSPEED_CACHE[key]


# ------------------------------------------------------------------------------------------------
# The NLP
# ------------------------------------------------------------------------------------------------
class _OCP:
    """The multiple-shooting NLP, laid out stage by stage ``[z_0, v_0, z_1, v_1, ..., z_N]`` (fatrop's order).

    Parameters of the NLP: ``[z_init, model parameters, bit-speed targets (N + 1)]``.
    """

    NV = 3  # r', q', slack

    def __init__(self, pm: PredictionModel, pressure: PressureTable, N: int, Ts: float, substeps: int,
                 s: NMPCSettings, torque_limit: float, pressure_rating: float, floor: float):
        # fatrop takes the initial state as a constraint of stage 0; the others fix z_0 by its bounds
        self.init_constraint = s.solver == "fatrop"
        self.pm, self.N, self.Ts, self.substeps, self.hold_excess = pm, N, Ts, substeps, s.hold_excess
        nz, nv, npar = pm.nz, self.NV, pm.model.p.numel()
        self.nz, self.npar = nz, npar
        F = pm.shooting_function(Ts, substeps, hold_excess=s.hold_excess)
        sig = pm.signals()
        z_init = ca.SX.sym("z_init", nz)
        p_model = ca.SX.sym("p_model", npar)
        target = ca.SX.sym("target", N + 1)
        # Scaled decision variables (z = Dz zs, v = Dv vs): the states span rad, rad/s, N m and m^3/s, and the
        # QP solvers (qrqp above all) need them of order one; constraints are scaled the same way.
        self.zscale = pm.state_scales()
        self.vscale = np.array([1.0, 1e-3, 1.0])
        Zs = [ca.SX.sym(f"z{k}", nz) for k in range(N + 1)]
        Vs = [ca.SX.sym(f"v{k}", nv) for k in range(N)]
        Z = [self.zscale * zs for zs in Zs]
        V = [self.vscale * vs for vs in Vs]
        iq = pm.index("flow")
        w, g, lbg, ubg, eq = [], [], [], [], []
        residuals, other = [], 0
        shoot: list = []
        self.g_gap, self.g_path = [], []
        sizes = [0]

        def add(expr, lo, hi, is_eq):
            start = sizes[0]
            n = int(expr.numel())
            sizes[0] += n
            g.append(expr)
            lbg.append(np.broadcast_to(lo, (n,)).astype(float))
            ubg.append(np.broadcast_to(hi, (n,)).astype(float))
            eq.extend([is_eq] * n)
            return np.arange(start, start + n)

        tl, pr = torque_limit, pressure_rating
        self.g_init = add((Z[0] - z_init) / self.zscale, 0.0, 0.0, True) if self.init_constraint else np.arange(0)
        for k in range(N):
            w += [Zs[k], Vs[k]]
            # the gap through a placeholder of the shooting map's value (RTIStep linearises it apart)
            shoot.append(ca.SX.sym(f"F{k}", nz))
            self.g_gap.append(add((Z[k + 1] - shoot[k]) / self.zscale, 0.0, 0.0, True))
            if k >= 1:
                y = sig(Z[k], p_model)
                bit, td, demand = y[0], y[1], y[2]
                self.g_path.append(add(ca.vertcat(demand / tl, bit + V[k][2], pressure.pressure_expr(Z[k][iq]) / pr),
                                       [-1.0, floor, -np.inf], [1.0, np.inf, 1.0], False))
                residuals += [math.sqrt(Ts * s.tracking_weight) * (bit - target[k]),
                              math.sqrt(Ts * s.stick_slip_weight) * (bit - td),
                              math.sqrt(Ts * s.top_drive_tracking_weight) * (td - target[k])]
                other += Ts * (s.power_weight * pressure.power_expr(Z[k][iq]) + s.flow_weight * Z[k][iq]
                               + s.floor_penalty * V[k][2])
            else:
                self.g_path.append(np.arange(0))
            residuals += [math.sqrt(Ts * s.reference_rate_weight) * V[k][0],
                          math.sqrt(Ts * s.flow_rate_weight) * V[k][1]]
        w.append(Zs[N])
        y = sig(Z[N], p_model)
        self.g_terminal = add(ca.vertcat(y[2] / tl, pressure.pressure_expr(Z[N][iq]) / pr), [-1.0, -np.inf],
                              [1.0, 1.0], False)
        residuals += [math.sqrt(Ts * s.tracking_weight + s.terminal_weight) * (y[0] - target[N]),
                      math.sqrt(Ts * s.stick_slip_weight) * (y[0] - y[1]),
                      math.sqrt(Ts * s.top_drive_tracking_weight + s.terminal_weight) * (y[1] - target[N])]
        other += Ts * (s.power_weight * pressure.power_expr(Z[N][iq]) + s.flow_weight * Z[N][iq])
        R = ca.vertcat(*residuals)
        x = ca.vertcat(*w)
        self.x = x
        self.p = ca.vertcat(z_init, p_model, target)
        self.f = ca.sumsqr(R) + other
        # g_shoot: the constraints with the shooting map's values as the symbols `shoot` (N of them, nz each)
        self.g_shoot, self.shoot = ca.vertcat(*g), ca.vertcat(*shoot)
        self.g = ca.substitute(self.g_shoot, self.shoot, ca.vertcat(*[F(Z[k], V[k][:2], p_model) for k in range(N)]))
        self.Z, self.V, self.p_model = Z, V, p_model
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.equality = eq
        self.nx = int(x.numel())
        stride = nz + nv
        self.iz = np.array([k * stride + np.arange(nz) for k in range(N + 1)])      # (N+1, nz)
        self.iv = np.array([k * stride + nz + np.arange(nv) for k in range(N)])     # (N, nv)
        self.xscale = np.empty(self.nx)
        self.xscale[self.iz] = self.zscale
        self.xscale[self.iv] = self.vscale
        self.R, self.other = R, other

    def gauss_newton_hessian(self, upper: bool) -> ca.Function:
        """``(x, p, lam_f, lam_g) -> lam_f (2 J_R' J_R + hess(other))``: the Gauss-Newton Lagrangian Hessian.

        ``other`` (the pump's power, convex for q >= 0, and the linear slack penalty) keeps its exact Hessian;
        the constraints' curvature is dropped.  ``upper``: the upper triangle (IPOPT), else the full
        symmetric matrix (``sqpmethod``).
        """
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", self.g.numel())
        JR = ca.jacobian(self.R, self.x)
        H = lam_f * (2 * ca.mtimes(JR.T, JR) + ca.hessian(self.other, self.x)[0])
        return ca.Function("nlp_hess_l", [self.x, self.p, lam_f, lam_g], [ca.triu(H) if upper else H],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])

    def solver(self, s: NMPCSettings, budget: float) -> ca.Function:
        nlp = {"x": self.x, "p": self.p, "f": self.f, "g": self.g}
        common = {"print_time": False, "error_on_fail": False}
        if s.hessian == "gauss-newton" and s.solver != "fatrop":      # fatrop takes no hess_lag: exact
            common["hess_lag"] = self.gauss_newton_hessian(upper=s.solver == "ipopt")
        if s.solver == "ipopt":
            ipopt = {"print_level": 0, "sb": "yes", "max_iter": s.max_iter, "tol": s.tolerance,
                     "acceptable_tol": 1e-4, "warm_start_init_point": "yes",
                     "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                     "mu_init": 1e-3, "linear_solver": "mumps",
                     ("max_cpu_time" if s.budget_clock == "cpu" else "max_wall_time"): float(budget)}
            opts = dict(common, ipopt=ipopt)
            return ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        if s.solver == "fatrop":
            opts = dict(common, structure_detection="auto", equality=self.equality, expand=True,
                        fatrop={"print_level": 0, "max_iter": s.max_iter, "tol": s.tolerance, "mu_init": 1e-3,
                                "warm_start_init_point": True})
            return ca.nlpsol("nmpc_fatrop", "fatrop", nlp, opts)
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if s.qpsol == "qrqp":
            qp_opts.update(print_iter=False, print_header=False, print_info=False)
        elif s.qpsol == "osqp":
            qp_opts.update(osqp={"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 20000,
                                 "polish": True}, warm_start_primal=True, warm_start_dual=True)
        elif s.qpsol == "hpipm":
            N, nz, nv = self.N, self.nz, self.NV
            ng = [0] + [3] * (N - 1) + [2]
            # CasADi's HPIPM interface boxes every variable and stands in `inf` (default 1e8) for infinite
            # bounds; with bounds that wide HPIPM's interior point stalls at its iteration limit (status 1,
            # which sqpmethod does not see) and the RTI iterate stops closing its gaps.  The variables are
            # scaled to order one, so 1e4 is unbounded in practice.
            qp_opts.update(N=N, nx=[nz] * (N + 1), nu=[nv] * N + [0], ng=ng, inf=1e4, hpipm=dict(HPIPM_OPTIONS))
        opts = dict(common, qpsol=s.qpsol, qpsol_options=qp_opts,
                    max_iter=1 if s.solver == "rti" else s.max_iter, max_iter_ls=0 if s.solver == "rti" else 3,
                    tol_pr=s.tolerance, tol_du=s.tolerance, print_header=False, print_iteration=False,
                    print_status=False)
        solver = ca.nlpsol(f"nmpc_{s.solver}", "sqpmethod", nlp, opts)
        if s.solver == "rti":
            self.qp_opts = qp_opts
            self.rti = RTIStep(self, solver, s.qpsol, qp_opts)
        return solver


class RTIStep:
    """One Gauss-Newton SQP iteration of the OCP, as ``sqpmethod`` with ``max_iter = 1`` takes it, without its overhead.

    ``sqpmethod`` (max_iter 1, no line search) linearises at the guess, solves one QP, takes the full step and then
    linearises again at the new point to test convergence -- a second evaluation of the constraint Jacobian that
    an RTI step throws away -- and copies its work vectors around the QP.  Here the step is one linearisation and
    the same ``conic`` with the same options:

        min_dx  1/2 dx' H dx + grad_f' dx   s.t.  lbg - g <= J dx <= ubg - g,  lbx - x <= dx <= ubx - x

    and ``x+ = x + dx``, the multipliers the QP's (the full step).

    The linearisation is one CasADi Function, ``rti_linearise: (x, p) -> (g, J, grad_f, H)``, called through its
    buffer.  With a C compiler, the shooting map with its Jacobians over the N intervals
    (:meth:`PredictionModel.shooting_sensitivity`: one RK4 substep kernel mapped over the intervals, compiled
    once per machine and cached on disk) feeds a small SX function that assembles the constraints, their
    Jacobian and the cost's gradient with the map's values and Jacobians in place of the symbolic map
    (``_OCP.g_shoot``), and ``sqpmethod``'s ``nlp_jac_fg`` -- the whole Jacobian differentiated through the
    unrolled RK4 steps, 383 k instructions in the virtual machine -- is not called (3.8x less time, measured by
    ``stickslip bench mpc``).  Without a compiler it is ``nlp_jac_fg``.  ``H`` is ``sqpmethod``'s own Gauss-Newton
    Hessian (``nlp_hess_l``).  ``tests/test_mpc.py`` checks that the step equals ``sqpmethod``'s to rounding along a closed loop.
    """

    def __init__(self, ocp: "_OCP", solver: ca.Function, qpsol: str, qp_opts: dict):
        N, nz = ocp.N, ocp.nz
        hess_l = solver.get_function("nlp_hess_l")
        if compiler_available():
            dF = compiled(ocp.pm.shooting_sensitivity(ocp.Ts, ocp.substeps, ocp.hold_excess).map(N))
            F = ocp.pm.shooting_function(ocp.Ts, ocp.substeps, ocp.hold_excess)
            assemble = self._assembly(ocp, F.sparsity_jac(0, 0), F.sparsity_jac(1, 0))
        x = ca.MX.sym("x", ocp.nx)
        p = ca.MX.sym("p", ocp.p.numel())
        if compiler_available():
            Z = ca.reshape(x[ocp.iz.ravel().tolist()], nz, N + 1) * ca.repmat(ca.DM(ocp.zscale), 1, N + 1)
            V = ca.reshape(x[ocp.iv[:, :2].ravel().tolist()], 2, N) * ca.repmat(ca.DM(ocp.vscale[:2]), 1, N)
            Fv, A, B = dF(Z[:, :N], V, p[nz:nz + ocp.npar])
            g, jac, grad = assemble(x, p, Fv, A, B)
        else:       # the mapped kernel in the virtual machine (2.5 ms) is slower than sqpmethod's own Jacobian (1.6 ms)
            _, grad, g, jac = solver.get_function("nlp_jac_fg")(x, p)
        hess = hess_l(x, p, 1.0, ca.DM.zeros(ocp.g.numel()))   # Gauss-Newton: the constraints' multipliers do not enter
        self.linearise = ca.Function("rti_linearise", [x, p], [g, jac, grad, hess], ["x", "p"],
                                     ["g", "jac_g", "grad_f", "hess"])
        self.qp = ca.conic("rti_qp", qpsol, {"h": hess_l.sparsity_out(0), "a": self.linearise.sparsity_out(1)}, qp_opts)
        # through its buffer (a plain call converts every input and output, 30-80 us a call).  The QP is called
        # plainly: through a buffer, HPIPM's interface returned other solutions after some steps of a closed loop
        self._linearise = BufferedFunction(self.linearise)
        self._sparsity = {name: self.linearise.sparsity_out(name) for name in ("jac_g", "hess")}

    @staticmethod
    def _assembly(ocp: "_OCP", sp_z: ca.Sparsity, sp_v: ca.Sparsity) -> ca.Function:
        """``(x, p, F (nz, N), A (nz, nz N), B (nz, 2 N)) -> (g, J, grad_f)``: the OCP's constraints with the shooting
        map's values ``F``, and their Jacobian with the map's Jacobians ``A = dF/dz``, ``B = dF/dv`` (unscaled, on the
        map's structural sparsity ``sp_z``, ``sp_v``: the QP keeps ``sqpmethod``'s sparsity)."""
        N, nz = ocp.N, ocp.nz
        Fv, A, B = ca.SX.sym("F", nz, N), ca.SX.sym("A", nz, nz * N), ca.SX.sym("B", nz, 2 * N)
        rz, cz = sp_z.get_triplet()
        rv, cv = sp_v.get_triplet()
        linear = []
        for k in range(N):
            Ak = ca.SX(sp_z, ca.vertcat(*[A[i, k * nz + j] for i, j in zip(rz, cz)]))
            Bk = ca.SX(sp_v, ca.vertcat(*[B[i, k * 2 + j] for i, j in zip(rv, cv)]))
            linear.append(ca.mtimes(Ak, ocp.Z[k]) + ca.mtimes(Bk, ocp.V[k][:2]))    # the map's first-order part
        g = ca.substitute(ocp.g_shoot, ocp.shoot, ca.vec(Fv))
        jac = ca.jacobian(ca.substitute(ocp.g_shoot, ocp.shoot, ca.vertcat(*linear)), ocp.x)
        return ca.Function("rti_assemble", [ocp.x, ocp.p, Fv, A, B], [g, jac, ca.gradient(ocp.f, ocp.x)],
                           ["x", "p", "F", "A", "B"], ["g", "jac_g", "grad_f"])

    def __call__(self, x0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray,
                 ubg: np.ndarray) -> tuple[bool, str, np.ndarray, np.ndarray, np.ndarray]:
        """``(ok, status, x+, lam_x, lam_g)`` from the guess ``x0`` (scaled variables, as the NLP's)."""
        g, jac, grad, hess = self._linearise(x0, p)
        sol = self.qp(h=ca.DM(self._sparsity["hess"], hess), g=grad, a=ca.DM(self._sparsity["jac_g"], jac),
                      lba=lbg - g, uba=ubg - g, lbx=lbx - x0, ubx=ubx - x0)
        stats = self.qp.stats()
        # sqpmethod's status after its single iteration (its QP's failure flag is all it reads either)
        status = "Maximum_Iterations_Exceeded" if stats.get("success", False) else \
            f"QP failed: {stats.get('unified_return_status', stats.get('return_status', 'unknown'))}"
        return (bool(stats.get("success", False)), status, x0 + sol["x"].full().ravel(), sol["lam_x"].full().ravel(),
                sol["lam_a"].full().ravel())


# ------------------------------------------------------------------------------------------------
# The controller
# ------------------------------------------------------------------------------------------------
class NMPCController(Controller):
    """Nonlinear MPC of the speed reference (and the flow) for stick-slip suppression.

    Parameters
    ----------
    settings : NMPCSettings, optional
    drive_flow : bool
        ``True`` (``nmpc``): drives ``("speed_reference", "flow")``.  ``False`` (``nmpc-speed``): drives only
        the speed reference; the flow the runner holds (the driller's set point) enters the prediction.
    grid : TableGrid, optional
        Where the averaged law is tabulated.
    name : str, optional

    Attributes
    ----------
    log : list of StepRecord
        One record per step.
    fallbacks : int
        Steps that fell back to the SoftSpeed-like PI; ``fallback_reasons`` counts them by reason.
    plan : dict
        The last solution: ``time`` (N + 1), ``bit_speed``, ``top_drive_speed``, ``speed_reference``,
        ``flow``, ``motor_torque_demand`` (N + 1) [SI].
    """

    def __init__(self, settings: NMPCSettings | None = None, drive_flow: bool = True, grid: TableGrid | None = None,
                 name: str | None = None):
        self.settings = settings or NMPCSettings()
        self.drive_flow = bool(drive_flow)
        self.drives = ("speed_reference", "flow") if self.drive_flow else ("speed_reference",)
        base = "nmpc" if self.drive_flow else "nmpc-speed"
        self.name = name or (base if self.settings.solver == "ipopt" else f"{base} ({self.settings.solver})")
        self.grid = grid
        self._ctx: ControlContext | None = None
        self.log: list[StepRecord] = []
        self.fallbacks = 0
        self.fallback_reasons: collections.Counter = collections.Counter()
        self.plan: dict = {}

    def set_speed_window(self, setpoint: float, window: tuple[float, float]) -> None:
        """Keep the speed reference in ``window`` [rad/s] (a constraint of the OCP; the speed advisor moves it when it
        moves the set point, issue 16).  ``setpoint`` [rad/s] is the set point it moved to (the advisor's, read
        through the context)."""
        from dataclasses import replace
        lo, hi = float(window[0]), float(window[1])
        self.settings = replace(self.settings, speed_window=(lo, hi))
        if getattr(self, "fallback", None) is not None:
            self.fallback.window = (lo, hi)

    # -- set-up ---------------------------------------------------------------------------------------
    def declare(self, basis: DesignBasis, bit_rock: str = "tucker-wang") -> DesignModel:
        """The design model this controller predicts with, from the design basis (``settings.string_elements``: 1,
        the fitted pendulum; more, the coarse string: :func:`toolbox.design_model.design_model`)."""
        return design_model(basis, self.settings.string_elements, bit_rock, "speed-loop", self.settings.string_friction)

    def reset(self, context: ControlContext) -> None:
        s = self.settings
        Ts = context.sample_time
        if not (0.05 - 1e-9 <= Ts <= 0.1 + 1e-9):
            raise ValueError(f"{self.name}: controller sample time {Ts:g} s; the NMPC's shooting interval is the "
                             "controller sample and must lie in 0.05-0.1 s (run with controller_every = 5 to 10 at "
                             "the 100 Hz drive)")
        delay = context.computation_delay / Ts
        if abs(delay - round(delay)) > 1e-6:
            raise ValueError(f"{self.name}: computation delay {context.computation_delay:g} s is not a whole number "
                             f"of controller samples ({Ts:g} s)")
        self.delay_steps = d = int(round(delay))
        self.N = N = int(math.ceil(s.horizon / Ts - 1e-9))
        if N <= d + 1:
            raise ValueError(f"{self.name}: the horizon ({N} intervals) must exceed the delay ({d}) + 1")
        self._ctx, self.Ts = context, Ts
        self.budget = Ts if s.time_budget is None else s.time_budget
        pump = context.rig.pump
        self.q_min = pump.minimum_flow if s.min_flow is None else max(s.min_flow, pump.minimum_flow)
        self.q_max = context.rated_flow
        if self.q_min > self.q_max:
            raise ValueError(f"{self.name}: the smallest admissible flow {self.q_min * 1e3:g} L/s exceeds the rated "
                             f"flow {self.q_max * 1e3:g} L/s")
        # The prediction model: the declared design model of the basis, never the plant (docs/robustness.md).
        self.design_model = dm = self.declare(context.design, context.config.bit_rock)
        self.pm = build_prediction_model(dm.params, context.config.bit_rock, context.tool,
                                         max_flow=max(context.rated_flow, 1e-3),
                                         string_elements=dm.config.string_elements, grid=self.grid,
                                         lumped_friction=dm.config.lumped_friction)
        self.substeps = s.substeps or self.pm.stable_substeps(Ts, rock_factor=s.stiffness_rock_factor,
                                                              max_flow=self.q_max)
        self.pressure = PressureTable(context.standpipe_pressure, pump.max_flow)
        key = (self.pm.model.name, id(self.pm.table), tuple(self.pressure.pressures), N, Ts, self.substeps,
               # the speed window is a bound, not part of the NLP: a moved window reuses the solver
               repr(dataclasses.replace(s, speed_window=NMPCSettings.speed_window)),
               context.params["motor_torque_limit"], pump.pressure_rating, self.budget)
        cached = _SOLVERS.get(key)
        if cached is None or cached[0].pm.table is not self.pm.table:
            ocp = _OCP(self.pm, self.pressure, N, Ts, self.substeps, s, context.params["motor_torque_limit"],
                       pump.pressure_rating, s.bit_speed_floor)
            cached = (ocp, ocp.solver(s, self.budget))
            _SOLVERS[key] = cached
        self.ocp, self.solver = cached
        self.p_model = self.pm.parameter_vector(1.0)
        self._disturbance = 0.0       # [N m] the estimate's bit-torque disturbance of the current step
        self._friction_scale = 1.0    # [-] the estimate's scale on the along-string friction of the current step
        self.kp = context.params["speed_loop_gain"]
        self.limit = context.params["motor_torque_limit"]
        self.fallback = SoftSpeedFallback(context, d, s.speed_window)
        self._startup = None
        if s.startup == "ztorque":
            self._startup = ztorque_controller(context.params)
            self._startup.reset(context)
        self._broke_out, self._above, self._settled_since = False, False, None
        # the design basis' break-out torque [N m] and string damping [N m s/rad] (the start's abort test)
        self._breakout_torque = context.params.max_bit_torque_per_wob() * context.params["wob"]
        self._design_damping = self.design_model.params["torsional_damping"]
        self._over_since: float | None = None
        self.startup_reason: str | None = None
        self.startup_end: float | None = None
        # mirrors of the rig's actuators: the applied reference now, and the targets in flight (None: set point)
        self._ref_now: float | None = None
        self._t_last = 0.0
        self._in_flight: collections.deque = collections.deque([None] * d)
        self._last_flow_target: float | None = None
        self._guess: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._warm = False
        self._cache: dict = {}
        self.log, self.fallbacks, self.fallback_reasons, self.plan = [], 0, collections.Counter(), {}
        self._warm_up()

    def _warm_up(self) -> None:
        """One untimed solve from steady drilling at the set point: the solver's first-call set-up costs 0.1-0.3 s."""
        ctx = self._ctx
        w = ctx.speed_setpoint(0.0)
        q = min(max(ctx.flow_setpoint(0.0), self.q_min), self.q_max)
        z0 = np.r_[self.pm.equilibrium_guess(w, flow=q), w, q]
        fixed = [np.zeros(2)] * self.delay_steps
        try:
            self._solve(z0, fixed, np.full(self.N + 1, w), 0.0, record_plan=False)
        except Exception as err:  # the warm-up only prepares memory; a failure here is not fatal
            logger.warning("%s: warm-up solve failed: %s", self.name, err)
        self._guess = self._lam_x = self._lam_g = None
        self._warm = False

    # -- the step ---------------------------------------------------------------------------------------
    def step(self, t: float, measurement: Measurement, estimate: Estimate | None = None) -> Command:
        ctx, Ts, d = self._ctx, self.Ts, self.delay_steps
        if ctx is None:
            raise RuntimeError(f"{self.name}: step() before reset()")
        self._advance_mirror(t, measurement)
        setpoint = ctx.speed_setpoint(t)
        # the targets in flight act over the first d intervals: the fixed part of the plan
        r, q = self._ref_now, measurement.flow
        fixed = []
        for j, target in enumerate(self._in_flight):
            tr, tq = self._target(target, t + j * Ts)
            r1, q1 = self._propagate(r, q, tr, tq)
            fixed.append(np.array([(r1 - r) / Ts, (q1 - q) / Ts]))
            r, q = r1, q1
        reason, status_text, solve_time, iterations = "", "not run", math.nan, -1
        self._wall_time = math.nan
        cmd_ref = cmd_flow = None
        z0 = None
        if self._startup is not None:
            ref = self._startup.step(t, measurement, estimate).speed_reference
            if not (self._startup_abandoned(t, measurement) or self._startup_over(t, estimate, setpoint)):
                return self._startup_command(t, ref, measurement, setpoint)
        if estimate is None:
            reason = "no estimate"
        elif not estimate.consistent:
            reason = "inconsistent estimate"
        else:
            missing = self.pm.missing_estimates(estimate)
            if missing:
                raise KeyError(f"{self.name}: the estimate lacks {', '.join(missing)} (it has {', '.join(estimate.names)})")
            integral = min(max(measurement.motor_torque, -self.limit), self.limit) - self.kp * (
                self._ref_now - estimate["top_drive_speed"])
            x0 = self.pm.state_from_estimate(estimate, integral)
            rock = estimate["rock_factor"]
            # offset-free: an estimated torque on the bit, when the estimator carries one, is held over the horizon
            self._disturbance = estimate[DISTURBANCE_ESTIMATE] if DISTURBANCE_ESTIMATE in estimate.names else 0.0
            # ... and a scale on the design model's along-string friction, when it carries one
            self._friction_scale = estimate[FRICTION_SCALE_ESTIMATE] if FRICTION_SCALE_ESTIMATE in estimate.names else 1.0
            z0 = np.r_[x0, self._ref_now, measurement.flow]
            if not (np.all(np.isfinite(z0)) and math.isfinite(rock) and rock > 0 and math.isfinite(self._disturbance)):
                reason = "non-finite estimate"
        if not reason:
            targets = np.array([ctx.speed_setpoint(t + k * Ts) for k in range(self.N + 1)])
            try:
                ok, status_text, solve_time, iterations, sol = self._solve(z0, fixed, targets, t, rock_factor=rock)
                if not ok:
                    reason = (f"time-out: {status_text}" if status_text in _IPOPT_TIME_OUT.values()
                              else f"solver: {status_text}")
                elif solve_time > self.budget:
                    reason = (f"time-out: {solve_time * 1e3:.1f} ms > {self.budget * 1e3:.0f} ms "
                              f"({self.settings.budget_clock} time)")
                else:
                    zc = sol[self.ocp.iz[d + 1]]
                    cmd_ref, cmd_flow = float(zc[self.pm.index("speed_reference")]), float(zc[self.pm.index("flow")])
                    if not (math.isfinite(cmd_ref) and math.isfinite(cmd_flow)):
                        reason = "non-finite result"
                    else:
                        for bound in (self.q_min, self.q_max):
                            if abs(cmd_flow - bound) < FLOW_SNAP:
                                cmd_flow = bound
            except Exception as err:  # a failed solve never stops the run: fall back for this step
                reason = f"exception: {type(err).__name__}: {err}"
        if reason:
            self.fallbacks += 1
            self.fallback_reasons[reason.split(":")[0]] += 1
            logger.warning("%s: t = %.2f s: fallback to the SoftSpeed-like PI (%s)", self.name, t, reason)
            cmd_ref = self.fallback.command(setpoint, measurement)
            cmd_flow = self._last_flow_target if self._last_flow_target is not None else min(
                max(measurement.flow, self.q_min), self.q_max)
            status = "fallback"
        else:
            self.fallback.track(setpoint, measurement)
            status = "ok"
        if not self.drive_flow:
            cmd_flow = None
        self._in_flight.append((cmd_ref, cmd_flow))
        self._last_flow_target = cmd_flow
        self.log.append(StepRecord(t, status, status_text, solve_time, iterations, reason, self.settings.budget_clock,
                                   self._wall_time))
        return Command(speed_reference=cmd_ref, flow=cmd_flow, status=status,
                       solve_time=None if math.isnan(solve_time) else solve_time,
                       info={"solver_status": status_text, "iterations": iterations, "reason": reason})

    def _startup_abandoned(self, t: float, measurement: Measurement) -> bool:
        """Whether the string holds more than the design's break-out torque before break-out
        (``NMPCSettings.startup_abort_margin``); ends the start-up for good when it does."""
        margin = self.settings.startup_abort_margin
        if margin is None or self._broke_out:
            return False
        spring = measurement.surface_torque - self._design_damping * measurement.top_drive_speed
        if not spring > (1.0 + margin) * self._breakout_torque:
            self._over_since = None
            return False
        self._over_since = t if self._over_since is None else self._over_since
        if t - self._over_since < 0.5 - 1e-9:
            return False
        self._startup, self.startup_end = None, t
        self.startup_reason = (f"abandoned: the string holds {spring / 1e3:.1f} kN m before break-out, above the "
                               f"design's {self._breakout_torque / 1e3:.1f} kN m")
        logger.info("%s: t = %.2f s: start-up %s; the NMPC takes over", self.name, t, self.startup_reason)
        return True

    def _startup_over(self, t: float, estimate: Estimate | None, setpoint: float) -> bool:
        """Whether the first slip is over (``NMPCSettings.startup``); ends the start-up for good when it is.

        Over, on a consistent estimate, once the estimated bit speed has passed half the set point (the break-out)
        and then either come back down through the set point (the slip's peak is behind) or stayed within 10 % of
        it for ``startup_settle``; or at ``startup_timeout`` whatever the bit does.
        """
        s = self.settings
        timed_out = t >= s.startup_timeout - 1e-9
        if not timed_out:
            if estimate is None or not estimate.consistent:
                self._settled_since = None
                return False
            w = estimate["bit_speed"]
            self._broke_out = self._broke_out or w > 0.5 * setpoint
            self._above = self._broke_out and (self._above or w > setpoint)
            if not self._broke_out:
                return False
            if abs(w - setpoint) > 0.1 * setpoint:
                self._settled_since = None
            elif self._settled_since is None:
                self._settled_since = t
            settled = self._settled_since is not None and t - self._settled_since >= s.startup_settle - 1e-9
            if not (settled or (self._above and w < setpoint)):
                return False
        self._startup, self.startup_end = None, t
        self.startup_reason = "time-out" if timed_out else "first slip over"
        logger.info("%s: t = %.2f s: start-up over (%s), the NMPC takes over", self.name, t, self.startup_reason)
        return True

    def _startup_command(self, t: float, ref: float, measurement: Measurement, setpoint: float) -> Command:
        """The start-up law's reference (below the window's top), the flow held; the mirrors and the fallback's
        integral kept current so the hand-over is bumpless."""
        hi = self.settings.speed_window[1]
        ref = float(min(max(ref, 0.0), hi, self.fallback.max_reference))
        cmd_flow = None
        if self.drive_flow:
            cmd_flow = self._last_flow_target if self._last_flow_target is not None else min(
                max(measurement.flow, self.q_min), self.q_max)
        self.fallback.track(setpoint, measurement)
        self._in_flight.append((ref, cmd_flow))
        self._last_flow_target = cmd_flow
        self.log.append(StepRecord(t, "startup", "not run", math.nan, -1, "", self.settings.budget_clock, math.nan))
        return Command(speed_reference=ref, flow=cmd_flow, status="startup", solve_time=None,
                       info={"solver_status": "not run", "iterations": -1, "reason": "start-up"})

    def why(self, actuator: str, asked: float, applied: float) -> str | None:
        """Why the plan moved ``actuator`` from the driller's ``asked`` to ``applied`` (SI), in one line.

        For the flow: the largest change of the bit torque the flow makes in the prediction model over
        bit speeds 0-2x the target (the flow's lever) against the flow's cost per second in the objective
        (``power_weight q p(q) + flow_weight q``), also as the speed error that costs as much.  ``None`` for
        an actuator this controller does not explain (the speed reference follows the plan's trade-offs).
        """
        if actuator != "flow" or self._ctx is None:
            return None
        s, ctx = self.settings, self._ctx
        cost = s.power_weight * asked * ctx.standpipe_pressure(asked) + s.flow_weight * asked     # [1/s]
        equal = math.sqrt(cost / s.tracking_weight) if s.tracking_weight > 0 else math.inf       # [rad/s]
        head = (f"{self.name} moved the flow from the driller's {asked * 1e3:.3g} L/s to {applied * 1e3:.3g} L/s: "
                f"{asked * 1e3:.3g} L/s costs {cost:.3g} per second in its objective (hydraulic power "
                f"{asked * ctx.standpipe_pressure(asked) / 1e3:.3g} kW), as much as a {equal:.2g} rad/s speed error")
        if self.pm.table is None:
            return head + "; without an oscillator on the string the flow has no lever on the bit torque"
        w = np.linspace(0.0, 2.0 * max(ctx.speed_setpoint(0.0), 1.0), 201)
        torque = self.pm.table.torque(w, asked)
        lever = float(np.max(np.abs(torque - self.pm.table.torque(w, applied))))                  # [N m]
        peak = max(float(np.max(np.abs(torque))), 1e-9)
        return (head + f", while in its prediction the flow moves the bit torque by at most {lever:.3g} N m "
                f"({100 * lever / peak:.2g} % of its {peak / 1e3:.3g} kN m peak): the flow's lever on the bit "
                "torque is below its cost")

    # -- actuator mirrors -----------------------------------------------------------------------------
    def _target(self, target, t: float) -> tuple[float, float]:
        """The (speed, flow) target the runner uses for a command in flight (``None``: the set points)."""
        ctx = self._ctx
        if target is None:
            return ctx.speed_setpoint(t), ctx.flow_setpoint(t)
        tr, tq = target
        return (ctx.speed_setpoint(t) if tr is None else tr), (ctx.flow_setpoint(t) if tq is None else tq)

    def _propagate(self, r: float, q: float, target_r: float, target_q: float) -> tuple[float, float]:
        """Reference and flow one controller sample later under the rig's range and rate limits."""
        rig, Ts = self._ctx.rig, self.Ts
        r1 = rate_limit(r, min(max(target_r, 0.0), rig.drive.max_speed_reference), rig.drive.speed_reference_rate_limit,
                        Ts)
        return r1, self._propagate_flow(q, target_q)

    def _propagate_flow(self, q: float, target_q: float) -> float:
        """The flow one controller sample later under the pump's range and rate limits and the rated flow."""
        p = self._ctx.rig.pump
        return min(rate_limit(q, min(max(target_q, p.minimum_flow), p.max_flow), p.flow_rate_limit, self.Ts),
                   self._ctx.rated_flow)

    def _advance_mirror(self, t: float, measurement: Measurement) -> None:
        if self._ref_now is None:                # first step: the drive's reference starts at the top drive's speed
            self._ref_now = measurement.top_drive_speed
            self._t_last = t
            return
        target = self._in_flight.popleft()
        tr, tq = self._target(target, self._t_last)
        self._ref_now, _ = self._propagate(self._ref_now, measurement.flow, tr, tq)
        self._t_last = t

    # -- solving ----------------------------------------------------------------------------------------
    def _bounds(self, z0: np.ndarray, fixed: list) -> tuple[np.ndarray, np.ndarray]:
        ocp, pm, s, N, Ts, d = self.ocp, self.pm, self.settings, self.N, self.Ts, self.delay_steps
        rig = self._ctx.rig
        lbx, ubx = np.full(ocp.nx, -np.inf), np.full(ocp.nx, np.inf)
        if not ocp.init_constraint:
            lbx[ocp.iz[0]] = ubx[ocp.iz[0]] = z0
        ir, iq = pm.index("speed_reference"), pm.index("flow")
        rate, qrate = rig.drive.speed_reference_rate_limit, rig.pump.flow_rate_limit
        lo_w, hi_w = s.speed_window
        hi_w = min(hi_w, rig.drive.max_speed_reference)
        # reference and flow after the fixed intervals
        r, q = z0[ir], z0[iq]
        for v in fixed:
            r, q = r + v[0] * Ts, q + v[1] * Ts
        n = np.maximum(np.arange(1, N + 1) - d, 0)          # the intervals the plan can still move, per node
        lbx[ocp.iz[1:, ir]] = np.minimum(lo_w, r + rate * n * Ts) - 1e-9
        ubx[ocp.iz[1:, ir]] = np.maximum(hi_w, r - rate * n * Ts) + 1e-9
        if self.drive_flow:             # (nmpc-speed: the held flow is fixed through its rates below)
            lbx[ocp.iz[1:, iq]] = np.minimum(self.q_min, q + qrate * n * Ts) - 1e-12
            ubx[ocp.iz[1:, iq]] = np.maximum(self.q_max, q - qrate * n * Ts) + 1e-12
        for k in range(d):                   # the commands in flight: fixed rates, no slack
            lbx[ocp.iv[k, :2]] = ubx[ocp.iv[k, :2]] = fixed[k]
        free = ocp.iv[d:]
        lbx[free[:, 0]], ubx[free[:, 0]] = -rate, rate
        if self.drive_flow:
            lbx[free[:, 1]], ubx[free[:, 1]] = -qrate, qrate
        else:                                # the flow the runner holds, rate-limited towards its set point
            rates = np.empty(N - d)
            for j, k in enumerate(range(d, N)):
                q1 = self._propagate_flow(q, self._ctx.flow_setpoint(self._t_last + k * Ts))
                rates[j], q = (q1 - q) / Ts, q1
            lbx[free[:, 1]] = ubx[free[:, 1]] = rates
        lbx[ocp.iv[:, 2]], ubx[ocp.iv[:, 2]] = 0.0, np.inf
        ubx[ocp.iv[:max(d, 1), 2]] = 0.0     # no slack in flight nor at the first node
        return lbx, ubx

    def _initial_guess(self, z0: np.ndarray, fixed: list, targets: np.ndarray, rock: float,
                       lbx: np.ndarray | None = None, ubx: np.ndarray | None = None,
                       p_model: np.ndarray | None = None) -> np.ndarray:
        """The previous plan's inputs shifted by one interval (cold: a ramp towards the target), and the states
        rolled out from ``z0`` with them.

        The roll-out closes every gap of the guess: a shifted multiple-shooting guess keeps the gaps of an
        unconverged iterate (an RTI step, a time-out), and a gap that sits on a stuck bit (the law's steep,
        stiff region) was seen to survive every later real-time iteration, holding the bit 2.7 % off target.
        """
        ocp, N, pm, Ts = self.ocp, self.N, self.pm, self.Ts
        if self._guess is not None:                   # shift the previous solution by one stage
            Vs = self._guess[ocp.iv]
            V = np.vstack([Vs[1:], Vs[-1:]])
            Zprev = self._guess[ocp.iz]
            Zprev = np.vstack([Zprev[1:], Zprev[-1:]])
        else:                                          # cold: ramp the reference towards the target
            V, Zprev = np.zeros((N, ocp.NV)), None
            rate = self._ctx.rig.drive.speed_reference_rate_limit
            r = z0[pm.index("speed_reference")]
            for k in range(N):
                V[k, 0] = float(np.clip((targets[k + 1] - r) / Ts, -rate, rate))
                r += V[k, 0] * Ts
        for k, v in enumerate(fixed):
            V[k, :2] = v
        V[:, 2] = 0.0
        if lbx is not None:
            V = np.clip(V, lbx[ocp.iv], ubx[ocp.iv])
        if "rollout" not in self._cache:
            # compiled, from one RK4 substep Function (the NLP's SX map to rounding): 0.7 ms less per step
            F = pm.substep_shooting(Ts, self.substeps, hold_excess=self.settings.hold_excess)
            self._cache["rollout"] = BufferedFunction(compiled(F.mapaccum("rollout", N)))
        Z = np.empty((N + 1, ocp.nz))
        Z[0] = z0
        p_model = self._parameters(rock) if p_model is None else p_model
        Z[1:] = self._cache["rollout"](z0, V[:, :2].T, np.tile(p_model[:, None], N))[0].reshape(N, ocp.nz)
        if not np.all(np.isfinite(Z)):
            Z = np.where(np.isfinite(Z), Z, z0 if Zprev is None else Zprev)
        w = np.empty(ocp.nx)
        w[ocp.iz] = Z
        w[ocp.iv] = V
        return w

    def _shifted_multipliers(self):
        ocp = self.ocp
        if self._lam_g is None:
            return None, None
        lam_x = self._lam_x.copy()
        lx = lam_x[ocp.iz]
        lam_x[ocp.iz] = np.vstack([lx[1:], lx[-1:]])
        lv = lam_x[ocp.iv]
        lam_x[ocp.iv] = np.vstack([lv[1:], lv[-1:]])
        lam_g = self._lam_g.copy()
        for k in range(self.N - 1):
            lam_g[ocp.g_gap[k]] = self._lam_g[ocp.g_gap[k + 1]]
            if k >= 1:
                lam_g[ocp.g_path[k]] = self._lam_g[ocp.g_path[k + 1]]
        return lam_x, lam_g

    def _parameters(self, rock_factor: float) -> np.ndarray:
        """``pm.parameter_vector(rock_factor, disturbance=d)`` with the step's bit-torque disturbance ``d`` [N m],
        without rebuilding the parameters' table at every step (the same numbers: the nominal vector with ``b0``
        times the rock factor and the disturbance in its slot; both friction factors times the step's friction
        scale, 1 unless the estimate carries one)."""
        if self._cache.get("p_model_of") is not self.pm:
            names = self.pm.model.parameter_names
            self._cache.update(p_model_of=self.pm, p_model=self.pm.parameter_vector(1.0), i_b0=names.index("b0"),
                               i_d=names.index(DISTURBANCE_ESTIMATE),
                               i_mu=[names.index(n) for n in ("friction_factor_cased", "friction_factor_open_hole")])
        p = self._cache["p_model"].copy()
        p[self._cache["i_b0"]] *= float(rock_factor)
        p[self._cache["i_d"]] = self._disturbance
        p[self._cache["i_mu"]] *= float(self._friction_scale)
        return p

    def _solve(self, z0, fixed, targets, t, rock_factor: float = 1.0, record_plan: bool = True):
        ocp, s = self.ocp, self.settings
        p_model = self._parameters(rock_factor)
        p = np.r_[z0, p_model, targets]
        lbx, ubx = self._bounds(z0, fixed)
        x0 = np.clip(self._initial_guess(z0, fixed, targets, rock_factor, lbx, ubx, p_model), lbx, ubx)
        D = ocp.xscale
        args = dict(x0=x0 / D, p=p, lbx=lbx / D, ubx=ubx / D, lbg=ocp.lbg, ubg=ocp.ubg)
        lam_x, lam_g = self._shifted_multipliers()
        if lam_g is not None:
            args.update(lam_x0=lam_x, lam_g0=lam_g)
        iterations = 1 if (s.solver == "rti" and self._warm) else (s.max_iter if s.solver == "rti" else 1)
        clock = CLOCKS[s.budget_clock]
        c0, self._wall0 = clock(), time.perf_counter()
        if s.solver == "rti" and self._warm and self.rti_step is not None:
            return self._rti_step(args, p_model, t, D, c0, record_plan)
        total_iter = 0
        for _ in range(iterations):
            sol = self.solver(**args)
            stats = self.solver.stats()
            total_iter += int(stats.get("iter_count", 0))
            if s.solver != "rti" or clock() - c0 > self.budget:
                break
            args.update(x0=sol["x"], lam_x0=sol["lam_x"], lam_g0=sol["lam_g"])
            if stats.get("return_status") == "Solve_Succeeded":
                break
        solve_time = clock() - c0
        self._wall_time = time.perf_counter() - self._wall0
        status = str(stats.get("return_status", "unknown"))
        x = np.asarray(sol["x"]).ravel() * D
        finite = bool(np.all(np.isfinite(x)))
        if s.solver in ("rti", "sqp"):
            # one iteration (rti) ends at the iteration limit; a step below tolerance is convergence
            ok = finite and status in ("Solve_Succeeded", "Maximum_Iterations_Exceeded",
                                       "Search_Direction_Becomes_Too_Small")
        else:
            ok = finite and (bool(stats.get("success", False)) or status in ("Solved_To_Acceptable_Level",))
        if ok:
            self._guess = x
            self._lam_x = np.asarray(sol["lam_x"]).ravel()
            self._lam_g = np.asarray(sol["lam_g"]).ravel()
            self._warm = True
            if record_plan:
                self._record_plan(x, p_model, t)
        elif finite:                               # a time-out's or failure's iterate still warm-starts the next step
            self._guess = x
            lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
            keep = np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g))
            self._lam_x, self._lam_g = (lam_x, lam_g) if keep else (None, None)
        else:
            self._guess = self._lam_x = self._lam_g = None
        return ok, status, solve_time, total_iter, x

    @property
    def rti_step(self):
        """The warm RTI step, ``(x0, p, lbx, ubx, lbg, ubg) -> (ok, status, x, lam_x, lam_g)``: the OCP's
        :class:`RTIStep` (``None`` without one: ``sqpmethod`` takes the step), unless one was set here (a test's
        injected failure, a user's own step)."""
        own = self.__dict__.get("_own_rti_step")
        return own if own is not None else getattr(getattr(self, "ocp", None), "rti", None)

    @rti_step.setter
    def rti_step(self, step) -> None:
        self._own_rti_step = step

    def _rti_step(self, args: dict, p_model: np.ndarray, t: float, D: np.ndarray, c0: float, record_plan: bool):
        """The warm RTI step (:class:`RTIStep`): the same iterate as one ``sqpmethod`` iteration, at less cost."""
        ok, status, xs, lam_x, lam_g = self.rti_step(args["x0"], args["p"], args["lbx"], args["ubx"], args["lbg"],
                                                     args["ubg"])
        solve_time = CLOCKS[self.settings.budget_clock]() - c0
        self._wall_time = time.perf_counter() - self._wall0
        x = xs * D
        finite = bool(np.all(np.isfinite(x)))
        ok = ok and finite
        if finite:
            self._guess = x
            keep = ok or (np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g)))
            self._lam_x, self._lam_g = (lam_x, lam_g) if keep else (None, None)
            if ok and record_plan:
                self._record_plan(x, p_model, t)
        else:
            self._guess = self._lam_x = self._lam_g = None
        return ok, status, solve_time, 1, x

    def _record_plan(self, x: np.ndarray, p_model: np.ndarray, t: float) -> None:
        self._plan_of = (x, p_model, t)          # the plan's signals are evaluated when `plan` is read

    @property
    def plan(self) -> dict:
        """The last solution's plan (see the class notes), evaluated from the stored iterate on first read."""
        if getattr(self, "_plan_of", None) is not None:
            self._plan = self._plan_from(*self._plan_of)
            self._plan_of = None
        return self._plan

    @plan.setter
    def plan(self, value: dict) -> None:
        self._plan, self._plan_of = value, None

    def _plan_from(self, x: np.ndarray, p_model: np.ndarray, t: float) -> dict:
        ocp, pm = self.ocp, self.pm
        Z = x[ocp.iz]
        if "signals" not in self._cache:
            self._cache["signals"] = pm.signals().map(self.N + 1)
        Y = np.asarray(self._cache["signals"](Z.T, p_model)).T
        return {"time": t + self.Ts * np.arange(self.N + 1), "bit_speed": Y[:, 0], "top_drive_speed": Y[:, 1],
                "motor_torque_demand": Y[:, 2], "speed_reference": Z[:, pm.index("speed_reference")],
                "flow": Z[:, pm.index("flow")]}

    # -- reporting ----------------------------------------------------------------------------------------
    def summary(self) -> dict:
        """Steps, fallbacks (by reason), solve times [s] (median, max) and iterations over the run."""
        times = np.array([r.solve_time for r in self.log if math.isfinite(r.solve_time)])
        return {"controller": self.name, "solver": self.settings.solver, "steps": len(self.log),
                "fallbacks": self.fallbacks, "fallback_reasons": dict(self.fallback_reasons),
                "startup": self.settings.startup, "startup_end": getattr(self, "startup_end", None),
                "startup_reason": getattr(self, "startup_reason", None),
                "solve_time_median": float(np.median(times)) if times.size else None,
                "solve_time_max": float(np.max(times)) if times.size else None,
                "iterations_median": float(np.median([r.iterations for r in self.log if r.iterations >= 0]))
                if times.size else None,
                "horizon_intervals": getattr(self, "N", None), "substeps": getattr(self, "substeps", None),
                **self.time_budget}

    @property
    def time_budget(self) -> dict:
        """The solve's budget: ``time_budget_s`` [s] (``None`` before ``reset``) and ``budget_clock``."""
        return {"time_budget_s": getattr(self, "budget", None), "budget_clock": self.settings.budget_clock}


_SOLVERS: dict = {}
#: HPIPM's own options (passed as ``qpsol_options["hpipm"]``).
HPIPM_OPTIONS = {"iter_max": 100}


def nmpc_controller(settings: NMPCSettings | None = None, **changes) -> NMPCController:
    """``nmpc``: the speed reference and the flow (``changes`` override fields of the settings)."""
    from dataclasses import replace
    return NMPCController(replace(settings or NMPCSettings(), **changes), drive_flow=True)


def nmpc_speed_controller(settings: NMPCSettings | None = None, **changes) -> NMPCController:
    """``nmpc-speed``: the same controller with the flow held at the runner's set point."""
    from dataclasses import replace
    return NMPCController(replace(settings or NMPCSettings(), **changes), drive_flow=False)
