"""The NMPC's prediction model: a reduced configuration of the one model builder, and the tabulated averaged law.

Two pieces (docs/mpc.md derives and validates them):

* :class:`BitTorqueTable` -- the oscillator's averaged bit-torque law (toolbox/averaged.py, about 16k
  CasADi instructions per evaluation: too slow inside an NLP) tabulated once per tool, bit-rock law and
  nominal load into a cubic B-spline (``casadi.interpolant(..., "bspline")``).  The table holds only
  the oscillator's **excess** over the plain law, per unit load::

      T_avg(w, q; W b0)  =  T_law(w; P)  +  W b0 * E(w, q, rho),      rho = W b0 / (W b0)_nominal

  The plain law ``T_law`` stays the exact symbolic expression of toolbox/bitrock.py (every parameter
  symbolic), so the table's error is a fraction of the excess -- itself below 2 % of the torque for
  the paper's tool and a few per cent for a tool with 100 times its impulse.  ``rho`` is the rock
  factor (the estimator's ``b0`` over its nominal value; the WOB enters the same way).  The B-spline is
  a CasADi Function that can be called on SX: the prediction model stays a plain SX model.
* :class:`PredictionModel` -- ``build_model(ModelConfig(coupling="none", top_drive="speed-loop",
  string_elements=N, oscillator="tabulated"), bit_torque_law=table.torque_expr)``: the torsional
  string (N = 1 by default), the top drive with its inertia and its (continuous) PI speed loop -- the
  twin of the drive's discrete loop -- and the oscillator through the tabulated law.  No dynamics are
  written here; this module only discretises them (RK4 on the model's own ``ode_function``), and
  augments the state with the speed reference and the flow, whose rates are the NMPC's inputs.

SI units throughout: speeds in rad/s, torques in N m, flow in m^3/s, pressures in Pa.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import casadi as ca
import numpy as np

from toolbox.averaged import averaged_bit_torque
from toolbox.bitrock import BIT_ROCK_LAWS, bit_rock_torque
from toolbox.closed_loop import Estimate
from toolbox.model import ModelConfig, SymbolicModel, build_model, input_as_parameter
from toolbox.parameters import PlantParameters

__all__ = ["TableGrid", "BitTorqueTable", "bit_torque_table", "PressureTable", "PredictionModel", "BufferedFunction",
           "build_prediction_model", "REQUIRED_ESTIMATES", "DISTURBANCE_ESTIMATE", "FRICTION_SCALE_ESTIMATE"]

#: What the prediction model reads from an :class:`~toolbox.closed_loop.Estimate`, by name.
REQUIRED_ESTIMATES = ("top_drive_speed", "twist", "bit_speed", "rock_factor")

#: An optional estimate the prediction holds over its horizon when the estimator carries it: a constant torque
#: [N m] on the bit, positive in the drilling direction (the builder's ``bit_torque_disturbance``, made a
#: parameter of the prediction model by :func:`toolbox.model.input_as_parameter`).  Absent: 0.
DISTURBANCE_ESTIMATE = "bit_torque_disturbance"

#: The estimate's scale [-] on the along-string friction factors (``controllers.estimation.FRICTION_SCALE``), held
#: over the horizon on a prediction model that carries the friction.
FRICTION_SCALE_ESTIMATE = "friction_scale"

#: RK4 is stable on the negative real axis up to h |lambda| = 2.785; the substeps keep h |lambda| below this.
RK4_STABILITY_MARGIN = 2.5


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled with the system C compiler and cached on disk by a hash of its C source
    (:func:`toolbox.radau.compiled`: once per machine, loaded in milliseconds afterwards); ``fn`` itself,
    run in CasADi's virtual machine, when no compiler is found."""
    from toolbox.radau import compiled as compile_cached
    return compile_cached(fn) if compiler_available() else fn


def compiler_available() -> bool:
    """True when a C compiler is on the PATH (:func:`toolbox.radau.compiler_available`)."""
    from toolbox.radau import compiler_available as available
    return available()


class BufferedFunction:
    """A CasADi Function called through its buffer on fixed numpy arrays (one per input and output, nonzeros in
    CasADi's column-major order): a plain Python call converts every input and output (30-80 us a call here).

    ``f(*inputs)`` copies the inputs into place, evaluates and returns the outputs' arrays -- views that the next
    call overwrites (copy what must outlive it).  Not thread-safe (one set of arrays)."""

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buffer, self._eval = fn.buffer()
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self, *inputs) -> list[np.ndarray]:
        for a, x in zip(self.inputs, inputs):
            a[:] = np.ravel(x, order="F")
        self._eval()
        return self.outputs



def _rk4(rhs, y, v, p, h):
    """One classical RK4 step of ``y' = rhs(y, v, p)`` over ``h`` [s], ``v`` and ``p`` held."""
    k1 = rhs(y, v, p)
    k2 = rhs(y + 0.5 * h * k1, v, p)
    k3 = rhs(y + 0.5 * h * k2, v, p)
    k4 = rhs(y + h * k3, v, p)
    return y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


# ------------------------------------------------------------------------------------------------
# The tabulated averaged law
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TableGrid:
    """Where the averaged law is tabulated.

    Attributes
    ----------
    speed_min, speed_max : float
        Bit-speed range [rad/s] (default -2 to 32 rad/s: a slight back-spin to 300 rpm, above the
        driller's 200 rpm window).  Outside it the excess is held at the edge value.
    n_speed : int
        Bit-speed knots (default 120), clustered at zero as ``w = a sinh(s)``.
    speed_cluster : float or None
        The clustering width ``a`` [rad/s]; ``None``: the law's own speed scale near zero
        (``1/b1`` = 0.52 rad/s for Tucker-Wang, ``stribeck_regularisation`` = 0.01 rad/s for Stribeck).
    n_flow : int
        Flow knots, uniform from 0 to the table's largest flow (default 15, about 3 L/s apart).
    rock_min, rock_max : float
        Rock-factor range [-] (default 0.5 to 2); clamped outside.
    n_rock : int
        Rock-factor knots, geometric (default 9; 7 leave 1.0 % error at rho = 1.85 for a 100x tool).
    """

    speed_min: float = -2.0
    speed_max: float = 32.0
    n_speed: int = 120
    speed_cluster: float | None = None
    n_flow: int = 15
    rock_min: float = 0.5
    rock_max: float = 2.0
    n_rock: int = 9

    def __post_init__(self) -> None:
        if not (self.speed_min < 0.0 < self.speed_max):
            raise ValueError(f"speed range [{self.speed_min}, {self.speed_max}] rad/s must contain 0 inside")
        if not (0.0 < self.rock_min < 1.0 < self.rock_max):
            raise ValueError(f"rock-factor range [{self.rock_min}, {self.rock_max}] must contain 1 inside")
        for name in ("n_speed", "n_flow", "n_rock"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 4):
                raise ValueError(f"{name} = {getattr(self, name)!r}: a cubic B-spline needs an integer >= 4")
        if self.speed_cluster is not None and not (math.isfinite(self.speed_cluster) and self.speed_cluster > 0):
            raise ValueError(f"speed_cluster = {self.speed_cluster!r} rad/s: must be finite and > 0")

    def speeds(self, cluster: float) -> np.ndarray:
        """Bit-speed knots [rad/s]: ``a sinh(s)``, uniform in ``s``, with a knot at 0."""
        s_lo, s_hi = -math.asinh(-self.speed_min / cluster), math.asinh(self.speed_max / cluster)
        m = max(2, int(round((self.n_speed - 1) * (-s_lo) / (s_hi - s_lo))))
        neg = cluster * np.sinh(np.linspace(s_lo, 0.0, m + 1))
        pos = cluster * np.sinh(np.linspace(0.0, s_hi, self.n_speed - m))
        return np.concatenate([neg[:-1], pos])


def _law_speed_scale(law: str, values: dict) -> float:
    if law == "tucker-wang":
        return 1.0 / values["b1"]
    return float(values["stribeck_regularisation"])


_TABLE_PARAMETERS = ("wob", "b0", "b1", "b2", "b3", "stribeck_static", "stribeck_kinetic", "stribeck_velocity",
                     "stribeck_regularisation", "bit_inertia", "tool_stiffness", "tool_damping")


class BitTorqueTable:
    """The averaged bit-torque law of one tool and bit-rock law, as a B-spline of its excess over the plain law.

    ``T(w, q) = T_law(w; P) + W b0 E(w, q, rho)`` with ``rho = W b0 / (W b0)_nominal``; ``E`` is the
    cubic B-spline of ``(averaged_bit_torque - bit_rock_torque) / (W b0)`` on the grid of
    :class:`TableGrid`.  The tool's link (``bit_inertia``, ``tool_stiffness``, ``tool_damping``) and the
    law's shape constants (``b1``-``b3`` or the Stribeck ratios) are frozen at their nominal values.

    Parameters
    ----------
    law : {"tucker-wang", "stribeck"}
    tool : object
        The oscillator (``train_terms``): ``toolbox.oscillator.seed000()``, a ``ScaledTool``, a data sheet.
    params : PlantParameters
        Nominal parameters: the load ``W b0`` the rock factor refers to, the law's constants, the tool link.
    max_flow : float
        Largest tabulated flow [m^3/s] (the pump's rated flow).
    grid : TableGrid, optional
    """

    def __init__(self, law: str, tool: Any, params: PlantParameters, max_flow: float, grid: TableGrid | None = None):
        if law not in BIT_ROCK_LAWS:
            raise ValueError(f"bit-rock law {law!r}: must be one of {', '.join(BIT_ROCK_LAWS)}")
        if not (math.isfinite(max_flow) and max_flow > 0):
            raise ValueError(f"max_flow = {max_flow!r} m^3/s: must be finite and > 0")
        self.law, self.tool, self.grid = law, tool, grid or TableGrid()
        values = params.as_dict()
        self.nominal = {k: float(values[k]) for k in _TABLE_PARAMETERS}
        self.reference_load = self.nominal["wob"] * self.nominal["b0"]        # W b0 [N m]
        g = self.grid
        cluster = g.speed_cluster if g.speed_cluster is not None else _law_speed_scale(law, values)
        self.speeds = g.speeds(cluster)
        self.flows = np.linspace(0.0, float(max_flow), g.n_flow)
        self.rock_factors = np.geomspace(g.rock_min, g.rock_max, g.n_rock)
        excess = np.empty((self.speeds.size, self.flows.size, self.rock_factors.size))
        for k, rho in enumerate(self.rock_factors):
            v = dict(values, b0=values["b0"] * rho)
            plain = bit_rock_torque(law, self.speeds, v)
            for j, q in enumerate(self.flows):
                excess[:, j, k] = (averaged_bit_torque(law, self.speeds, v, float(q), tool) - plain) / (
                    self.reference_load * rho)
        if not np.all(np.isfinite(excess)):
            raise ValueError("the averaged law is not finite on the table's grid")
        self.excess = excess
        self.interpolant: ca.Function = ca.interpolant(
            "averaged_excess", "bspline", [self.speeds, self.flows, self.rock_factors], excess.ravel(order="F"))

    # -- symbolic ---------------------------------------------------------------------------------
    def excess_expr(self, bit_speed: Any, flow: Any, P: Any) -> Any:
        """The oscillator's excess torque [N m], ``W b0 E(w, q, rho)``, as CasADi SX (inputs clamped to the table)."""
        load = P["wob"] * P["b0"]
        w = ca.fmin(ca.fmax(bit_speed, self.speeds[0]), self.speeds[-1])
        q = ca.fmin(ca.fmax(flow, self.flows[0]), self.flows[-1])
        rho = ca.fmin(ca.fmax(load / self.reference_load, self.rock_factors[0]), self.rock_factors[-1])
        return load * self.interpolant(ca.vertcat(w, q, rho))

    def torque_expr(self, law: str, bit_speed: Any, P: Any, flow: Any) -> Any:
        """The tabulated averaged law [N m]: the ``bit_torque_law`` hook of :func:`toolbox.model.build_model`."""
        if law != self.law:
            raise ValueError(f"the table holds the {self.law} law, the model asks for {law}")
        return bit_rock_torque(law, bit_speed, P) + self.excess_expr(bit_speed, flow, P)

    # -- numeric ----------------------------------------------------------------------------------
    def torque(self, bit_speed, flow: float, params: PlantParameters | dict | None = None) -> np.ndarray:
        """The tabulated averaged torque [N m] at bit speeds [rad/s] and ``flow`` [m^3/s].

        ``params`` (default the nominal ones) sets the load ``W b0`` (hence the rock factor) and the law.
        """
        values = dict(self.nominal) if params is None else (params.as_dict() if hasattr(params, "as_dict")
                                                             else dict(params))
        w = np.atleast_1d(np.asarray(bit_speed, float))
        load = values["wob"] * values["b0"]
        ws = np.clip(w, self.speeds[0], self.speeds[-1])
        q = float(np.clip(flow, self.flows[0], self.flows[-1]))
        rho = float(np.clip(load / self.reference_load, self.rock_factors[0], self.rock_factors[-1]))
        E = np.asarray(self.interpolant(np.vstack([ws, np.full_like(ws, q), np.full_like(ws, rho)]))).ravel()
        out = bit_rock_torque(self.law, w, values) + load * E
        return out if np.ndim(bit_speed) else float(out[0])


_TABLES: dict = {}


def bit_torque_table(law: str, tool: Any, params: PlantParameters, max_flow: float,
                     grid: TableGrid | None = None) -> BitTorqueTable:
    """A :class:`BitTorqueTable`, built once per tool, law, nominal load and grid and then reused (a sweep)."""
    grid = grid or TableGrid()
    values = params.as_dict()
    key = (law, id(tool), tuple(float(values[k]) for k in _TABLE_PARAMETERS), float(max_flow), grid)
    hit = _TABLES.get(key)
    if hit is None or hit.tool is not tool:
        hit = BitTorqueTable(law, tool, params, max_flow, grid)
        _TABLES[key] = hit
    return hit


# ------------------------------------------------------------------------------------------------
# Standpipe pressure
# ------------------------------------------------------------------------------------------------
class PressureTable:
    """Standpipe pressure ``p(q)`` [Pa] over the pump's range, as a smooth 1-D B-spline.

    Parameters
    ----------
    pressure : callable
        ``q [m^3/s] -> p [Pa]``: ``ControlContext.standpipe_pressure`` (circulation losses plus the tool).
    max_flow : float
        The pump's largest flow [m^3/s].
    n : int
        Knots (default 41).
    """

    def __init__(self, pressure: Callable[[float], float], max_flow: float, n: int = 41):
        self.flows = np.linspace(0.0, float(max_flow), n)
        self.pressures = np.array([float(pressure(float(q))) for q in self.flows])
        self.interpolant: ca.Function = ca.interpolant("standpipe_pressure", "bspline", [self.flows], self.pressures)

    def pressure_expr(self, flow: Any) -> Any:
        """Standpipe pressure [Pa] at ``flow`` (CasADi)."""
        return self.interpolant(ca.fmin(ca.fmax(flow, self.flows[0]), self.flows[-1]))

    def power_expr(self, flow: Any) -> Any:
        """Pump hydraulic power ``q p(q)`` [W] (CasADi)."""
        return flow * self.pressure_expr(flow)


# ------------------------------------------------------------------------------------------------
# The prediction model
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PredictionModel:
    """The reduced model the NMPC predicts with, and its discretisation.

    Augmented state ``z = [x; r; q]``: the model's states ``x`` (``twist``, ``bit_speed``,
    ``top_drive_speed``, ``speed_loop_integral`` for N = 1), the speed reference ``r`` [rad/s] and the
    flow ``q`` [m^3/s]; inputs ``v = [r', q']`` [rad/s^2, m^3/s^2], held over each shooting interval
    (the reference and the flow ramp, as the rig's rate limiters make them).

    Attributes
    ----------
    model : SymbolicModel
        ``build_model(ModelConfig(coupling="none", top_drive="speed-loop", disturbance_input=True, ...))`` with
        its ``bit_torque_disturbance`` input made the last parameter (:func:`toolbox.model.input_as_parameter`):
        the estimate of an unmodelled bit torque, held over the horizon.
    table : BitTorqueTable or None
        The tabulated averaged law (``None`` without a tool: the plain law, and the flow acts on
        nothing but the pump's power).
    params : PlantParameters
        Nominal parameters.
    split_model : SymbolicModel or None
        With a tool: the same configuration with the plain law and the builder's ``bit_torque_disturbance``
        input (``disturbance_input=True``), through which :meth:`shooting_function` can hold the table's
        excess torque over a shooting interval (``hold_excess``).
    """

    model: SymbolicModel
    table: BitTorqueTable | None
    params: PlantParameters
    split_model: SymbolicModel | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    # -- sizes and names ----------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        """Model states."""
        return self.model.nx

    @property
    def nz(self) -> int:
        """Augmented states (model states, speed reference, flow)."""
        return self.model.nx + 2

    @property
    def string_elements(self) -> int:
        return self.model.config.string_elements

    def index(self, name: str) -> int:
        """Index of a model state in ``z``; ``speed_reference`` and ``flow`` are the last two."""
        if name == "speed_reference":
            return self.nx
        if name == "flow":
            return self.nx + 1
        return self.model.state_index(name)

    def state_scales(self) -> np.ndarray:
        """Typical magnitudes of ``z`` for scaling an NLP: twists 10 rad, speeds 10 rad/s, the loop's integral
        1e4 N m, the reference 10 rad/s, the flow 0.01 m^3/s."""
        scales = []
        for name in self.model.state_names:
            scales.append(1e4 if name == "speed_loop_integral" else 10.0)
        return np.array(scales + [10.0, 0.01])

    # -- parameters ---------------------------------------------------------------------------------
    def parameter_vector(self, rock_factor: float = 1.0, params: PlantParameters | None = None,
                         disturbance: float = 0.0) -> np.ndarray:
        """The model's parameter vector with ``b0`` scaled by the rock factor [-] and the bit-torque disturbance
        ``disturbance`` [N m] (held over the horizon: the offset-free prediction)."""
        p = self.model.parameter_vector(params or self.params, **{DISTURBANCE_ESTIMATE: float(disturbance)})
        p[self.model.parameter_names.index("b0")] *= float(rock_factor)
        return p

    # -- symbolic pieces ----------------------------------------------------------------------------
    def _symbols(self):
        m = self.model
        z = ca.SX.sym("z", self.nz)
        v = ca.SX.sym("v", 2)
        x, r, q = z[:m.nx], z[m.nx], z[m.nx + 1]
        u = ca.SX.zeros(m.nu)
        u[m.input_index("speed_reference")] = r
        if "flow" in m.input_names:
            u[m.input_index("flow")] = q
        return z, v, x, u

    def augmented_rhs(self) -> ca.Function:
        """``(z, v, p) -> z'``: the model's right-hand side with ``r' = v_r``, ``q' = v_q``."""
        if "rhs" not in self._cache:
            z, v, x, u = self._symbols()
            f = self.model.ode_function()
            self._cache["rhs"] = ca.Function("zdot", [z, v, self.model.p],
                                             [ca.vertcat(f(x, u, self.model.p), v)], ["z", "v", "p"], ["zdot"])
        return self._cache["rhs"]

    def signals(self) -> ca.Function:
        """``(z, p) -> [bit_speed, top_drive_speed, motor_torque_demand, bit_torque]``.

        ``motor_torque_demand`` is the speed loop's unsaturated demand ``kp (r - w_td) + integral`` [N m]:
        the model's ``motor_torque`` output with its limit lifted (the constraint keeps the saturation off).
        """
        if "signals" not in self._cache:
            m = self.model
            z, _, x, u = self._symbols()
            y = m.output_function()(x, u, m.p)
            motor = y[m.output_index("motor_torque")]
            limit = m.p[m.parameter_names.index("motor_torque_limit")]
            demand = ca.substitute(motor, limit, ca.SX(1e30))
            self._cache["signals"] = ca.Function(
                "signals", [z, m.p], [ca.vertcat(y[m.output_index("bit_speed")], y[m.output_index("top_drive_speed")],
                                                 demand, y[m.output_index("bit_torque")])], ["z", "p"], ["y"])
        return self._cache["signals"]

    def shooting_function(self, step: float, substeps: int, hold_excess: bool = False) -> ca.Function:
        """``(z, v, p) -> z(t + step)``: ``substeps`` classical RK4 steps of :meth:`augmented_rhs` (SX).

        ``hold_excess`` (with a tool): the oscillator's excess torque ``W b0 E(w, q, rho)`` is evaluated once, at
        the interval's start, and held over it as the builder's bit-torque disturbance, while the plain law
        stays exact at every RK4 stage.  The excess is a small, slowly varying correction (< 2 % of the torque
        for the paper's tool), and the B-spline's derivatives are then taken once per interval instead of
        ``4 substeps`` times: the NLP's Jacobian costs 1.5 ms instead of ~50 ms.
        """
        hold = bool(hold_excess) and self.table is not None
        key = ("F", float(step), int(substeps), hold)
        if key not in self._cache:
            if not (math.isfinite(step) and step > 0 and substeps >= 1):
                raise ValueError(f"step = {step!r} s, substeps = {substeps!r}: need step > 0 and substeps >= 1")
            start, rhs = self._held_stages(hold)
            z, v, p = start.sx_in(0), ca.SX.sym("v", 2), start.sx_in(1)
            y = start(z, p)[0]
            for _ in range(substeps):
                y = _rk4(rhs, y, v, p, step / substeps)
            self._cache[key] = ca.Function("F", [z, v, p], [y[:self.nz]], ["z", "v", "p"], ["z_next"])
        return self._cache[key]

    def _held_stages(self, hold: bool) -> tuple[ca.Function, Any]:
        """The shooting map in two pieces, ``start: (z, p) -> (y0, dy0/dz)`` and the right-hand side ``rhs(y, v, p)``
        of ``y = [z; e]``: ``e`` the excess torque held over the interval (``e' = 0``; absent without ``hold``)."""
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", self.model.p.numel())
        if not hold:
            start = ca.Function("start", [z, p], [z, ca.SX.eye(self.nz)], ["z", "p"], ["y0", "dy0_dz"])
            return start, self.augmented_rhs()
        m = self.split_model
        f = m.ode_function()
        P = {name: p[i] for i, name in enumerate(m.parameter_names)}
        excess = self.table.excess_expr(z[self.model.state_index("bit_speed")], z[self.nx + 1], P)
        y0 = ca.vertcat(z, excess)
        start = ca.Function("start", [z, p], [y0, ca.jacobian(y0, z)], ["z", "p"], ["y0", "dy0_dz"])

        def rhs(yy, vv, pp):
            u = ca.SX.zeros(m.nu)
            u[m.input_index("speed_reference")] = yy[self.nx]
            # the excess brakes the bit; the estimated disturbance (the last parameter) adds to it
            u[m.input_index("bit_torque_disturbance")] = pp[-1] - yy[self.nz]
            return ca.vertcat(f(yy[:self.nx], u, pp[:-1]), vv, 0)
        return start, rhs

    def shooting_sensitivity(self, step: float, substeps: int, hold_excess: bool = False) -> ca.Function:
        """``(z, v, p) -> (z_next, dz_next/dz, dz_next/dv)``: :meth:`shooting_function` with its Jacobians, for a
        real-time iteration's linearisation (``z`` (nz, 1), ``v`` (2, 1); mappable over the intervals).

        Built from one RK4 substep carrying its sensitivities (``Y+ = A Y``, ``W+ = A W + B`` with ``A, B``
        the substep's Jacobians), called ``substeps`` times with the substep ``h`` as an input: about 1.4 k
        instructions for the pendulum's kernel, against 9.7 k for the unrolled interval's Jacobian, so that
        ``compiled(dF.map(N))`` (:func:`compiled`) compiles in about a second.  It gives the symbolic Jacobian
        of :meth:`shooting_function` to rounding (the chain rule taken in another order).
        """
        return self._interval(step, substeps, hold_excess, True)

    def substep_shooting(self, step: float, substeps: int, hold_excess: bool = False) -> ca.Function:
        """``(z, v, p) -> z_next``: :meth:`shooting_function` as one RK4 substep Function called ``substeps`` times
        (as :meth:`shooting_sensitivity`, without the Jacobians): the same map to rounding, small to compile."""
        return self._interval(step, substeps, hold_excess, False)

    def _interval(self, step: float, substeps: int, hold_excess: bool, sensitivities: bool):
        hold = bool(hold_excess) and self.table is not None
        key = ("interval", float(step), int(substeps), hold, bool(sensitivities))
        if key in self._cache:
            return self._cache[key]
        if not (math.isfinite(step) and step > 0 and substeps >= 1):
            raise ValueError(f"step = {step!r} s, substeps = {substeps!r}: need step > 0 and substeps >= 1")
        start, rhs = self._held_stages(hold)
        ny = self.nz + (1 if hold else 0)
        y, v, p, h = ca.SX.sym("y", ny), ca.SX.sym("v", 2), start.sx_in(1), ca.SX.sym("h")
        y1 = _rk4(rhs, y, v, p, h)
        if sensitivities:
            Y, W = ca.SX.sym("Y", ny, self.nz), ca.SX.sym("W", ny, 2)
            A, B = ca.jacobian(y1, y), ca.jacobian(y1, v)
            kernel = ca.Function("rk4_sensitivity", [y, Y, W, v, p, h], [y1, ca.mtimes(A, Y), ca.mtimes(A, W) + B])
        else:
            kernel = ca.Function("rk4_substep", [y, v, p, h], [y1])
        z, vv, pp = ca.MX.sym("z", self.nz), ca.MX.sym("v", 2), ca.MX.sym("p", p.numel())
        yk, Yk = start(z, pp)
        Wk = ca.MX.zeros(ny, 2)
        for _ in range(substeps):
            if sensitivities:
                yk, Yk, Wk = kernel(yk, Yk, Wk, vv, pp, step / substeps)
            else:
                yk = kernel(yk, vv, pp, step / substeps)
        if sensitivities:
            fn = ca.Function("dF", [z, vv, pp], [yk[:self.nz], Yk[:self.nz, :], Wk[:self.nz, :]], ["z", "v", "p"],
                             ["z_next", "dz_dz", "dz_dv"])
        else:
            fn = ca.Function("F_substeps", [z, vv, pp], [yk[:self.nz]], ["z", "v", "p"], ["z_next"])
        self._cache[key] = fn
        return fn

    def stable_substeps(self, step: float, speeds=(0.0, 0.5, 2.0, 10.0, 25.0), rock_factor: float = 2.0,
                        max_flow: float = 0.0) -> int:
        """RK4 substeps per ``step`` [s] that keep ``h |lambda| <= 2.5`` at the stiffest linearisation.

        The stiffest eigenvalue comes from the bit-rock law near zero speed (Tucker-Wang: slope
        ``W b0 (b1 + b2)`` = 55 kN m s/rad at 220 kN, so ``|lambda| ~ 120 1/s`` on the 455 kg m^2 string) and
        from the stiff speed loop (``~kp / J_td`` = 34 1/s).  Checked at the given bit speeds [rad/s], at the
        rock factor and flows 0 and ``max_flow``.
        """
        A_fn = self.model.jacobian_functions()
        lam = 0.0
        p = self.parameter_vector(rock_factor)
        for w in speeds:
            for q in {0.0, float(max_flow)}:
                x = self.equilibrium_guess(w)
                u = self.model.default_input(self.params.as_dict())
                u[self.model.input_index("speed_reference")] = w
                if "flow" in self.model.input_names:
                    u[self.model.input_index("flow")] = q
                A = np.asarray(A_fn(x, u, p)[0])
                lam = max(lam, float(np.max(np.abs(np.linalg.eigvals(A)))))
        return max(1, int(math.ceil(step * lam / RK4_STABILITY_MARGIN)))

    # -- states ---------------------------------------------------------------------------------------
    def equilibrium_guess(self, speed: float, rock_factor: float = 1.0, flow: float = 0.0) -> np.ndarray:
        """A state of steady rotation at ``speed`` [rad/s]: twist from the bit torque, the loop's integral holding it
        (and the string's contact friction where the model carries it: its ``string_friction_torque`` output, which
        depends on the node speeds alone)."""
        values = self.params.as_dict()
        values["b0"] *= rock_factor
        if self.table is not None:
            torque = float(self.table.torque(speed, flow, values))
        else:
            torque = float(bit_rock_torque(self.model.config.bit_rock, speed, values))
        x = np.zeros(self.nx)
        if "string_friction_torque" in self.model.output_names:
            rolling = self._fill(x.copy(), 0.0, speed, speed, 0.0)
            u = self.model.default_input(values)
            y = self.model.output_function()(rolling, u, self.parameter_vector(rock_factor))
            torque += float(y[self.model.output_index("string_friction_torque")])
        return self._fill(x, total_twist=torque / values["torsional_stiffness"], bit_speed=speed,
                          top_drive_speed=speed, integral=torque)

    def _fill(self, x: np.ndarray, total_twist: float, bit_speed: float, top_drive_speed: float,
              integral: float, named: dict | None = None) -> np.ndarray:
        m, N = self.model, self.string_elements
        named = named or {}
        for i, name in enumerate(m.state_names):
            if name in named:
                x[i] = named[name]
            elif name == "twist":
                x[i] = total_twist
            elif name.startswith("twist_"):
                x[i] = total_twist / N
            elif name == "bit_speed":
                x[i] = bit_speed
            elif name == "top_drive_speed":
                x[i] = top_drive_speed
            elif name.startswith("pipe_speed_"):
                j = int(name.rsplit("_", 1)[1])
                x[i] = top_drive_speed + (bit_speed - top_drive_speed) * j / N
            elif name == "speed_loop_integral":
                x[i] = integral
            else:  # pragma: no cover - every state of the reduced configurations is listed above
                raise KeyError(f"no initial value for the prediction state '{name}'")
        return x

    def missing_estimates(self, estimate: Estimate) -> list[str]:
        """What this model needs of ``estimate`` and it lacks: ``top_drive_speed``, ``bit_speed``, ``rock_factor`` and
        the twist, as the total ``twist`` or (N > 1) every element's ``twist_i``."""
        names = set(estimate.names)
        missing = [n for n in REQUIRED_ESTIMATES if n != "twist" and n not in names]
        element_twists = [n for n in self.model.state_names if n.startswith("twist_")]
        estimated_twists = {n for n in names if n.startswith("twist_")}
        if element_twists:      # N > 1: the total twist, or exactly this model's element twists
            ok = "twist" in names or estimated_twists == set(element_twists)
        else:                   # the pendulum: the total twist, or an N-element estimate's (summed)
            ok = "twist" in names or bool(estimated_twists)
        if not ok:
            missing.append("twist" if not element_twists else f"twist (or {', '.join(element_twists)})")
        return missing

    def state_from_estimate(self, estimate: Estimate, speed_loop_integral: float) -> np.ndarray:
        """The model's state from an estimate, read **by name** (``top_drive_speed``, ``twist``, ``bit_speed``).

        For N > 1 elements the total twist is spread evenly and the pipe nodes' speeds interpolated
        between the top drive and the bit, unless the estimate carries the element states by name (an
        N-element estimator's ``twist_i``, ``pipe_speed_i``: then its total twist is their sum).  The
        speed loop's integral [N m] is the drive's, which no estimator sees: the caller reconstructs it.
        """
        named = {n: estimate[n] for n in self.model.state_names if n in estimate.names}
        if "twist" in estimate.names:
            total = estimate["twist"]
        else:
            total = sum(estimate[n] for n in estimate.names if n.startswith("twist_"))
        x = np.zeros(self.nx)
        return self._fill(x, total_twist=total, bit_speed=estimate["bit_speed"],
                          top_drive_speed=estimate["top_drive_speed"], integral=speed_loop_integral, named=named)


def build_prediction_model(params: PlantParameters, bit_rock: str = "tucker-wang", tool: Any = None,
                           max_flow: float | None = None, string_elements: int = 1,
                           grid: TableGrid | None = None, lumped_friction: Any = None) -> PredictionModel:
    """The NMPC's prediction model, from :func:`toolbox.model.build_model`.

    Parameters
    ----------
    params : PlantParameters
        Nominal parameters (the speed loop's gains, the limit, the string, the bit-rock law).
    bit_rock : {"tucker-wang", "stribeck"}
    tool : object, optional
        The oscillator; with one, the model has the ``flow`` input and the tabulated averaged law.
    max_flow : float, optional
        Largest tabulated flow [m^3/s] (the pump's rated flow); needed with a tool.
    string_elements : int
        N lumped string elements (default 1, the paper's pendulum).
    grid : TableGrid, optional
    lumped_friction : toolbox.drillstring.LumpedFriction, optional
        The along-string contact friction on the lumped nodes (``ModelConfig.lumped_friction``: the design
        model's, toolbox/design_model.py).
    """
    if tool is None:
        config = ModelConfig(coupling="none", bit_rock=bit_rock, string_elements=string_elements,
                             top_drive="speed-loop", disturbance_input=True, lumped_friction=lumped_friction)
        return PredictionModel(input_as_parameter(build_model(config), DISTURBANCE_ESTIMATE), None, params)
    if max_flow is None:
        raise ValueError("a prediction model with a tool needs max_flow (the pump's rated flow, m^3/s)")
    table = bit_torque_table(bit_rock, tool, params, max_flow, grid)
    config = ModelConfig(coupling="none", bit_rock=bit_rock, string_elements=string_elements,
                         top_drive="speed-loop", oscillator="tabulated", disturbance_input=True,
                         lumped_friction=lumped_friction)
    split = dataclasses.replace(config, oscillator="off")
    model = input_as_parameter(build_model(config, bit_torque_law=table.torque_expr), DISTURBANCE_ESTIMATE)
    return PredictionModel(model, table, params, build_model(split))
