"""Steady drilling equilibria (operating points) of the CasADi plant.

A steady drilling state turns every node of the string at the top-drive speed
``Omega``; the twist of each element carries the steady bit torque
``T_bit(Omega)``; a top drive with inertia holds ``Omega`` with a motor torque
equal to ``T_bit(Omega)`` (and a built-in speed loop's integrator holds that
torque).  :func:`find_equilibrium` solves ``f(x, u, p) = 0`` for these states
with a damped Newton iteration on the exact CasADi Jacobian, starting from the
analytic guess above, and checks the result.

Two parts of the model need a decision, documented here and in
``docs/linear-design.md``:

* **Angles are cyclic.**  ``bit_angle`` / ``bha_angle`` grow at ``Omega``
  (``phi' = Omega``); they have no equilibrium.  They are left out of the
  equations and unknowns (their value is kept at 0).  The linearisation drops
  them when nothing depends on them (see :mod:`toolbox.linearize`).
* **The lateral BHA has no static equilibrium when e > 0.**  The unbalance
  ``m_t e phi'^2 e^{i phi}`` is a rotating force: the steady lateral motion is a
  forced whirl at the spin speed, not a fixed point in the inertial frame.  For
  the one-/two-way models the equilibrium is therefore computed for the
  *centred, balanced* BHA (``eccentricity = 0``): the BHA sags statically to
  ``x = m_t g sin(alpha) / k(Omega)`` (1.6 nm for seed 001), far from the wall
  (no contact force, no wall friction, ``T_lat = 0``).  The parameters actually
  used are returned in :attr:`Equilibrium.params` and the change is listed in
  :attr:`Equilibrium.notes`.  The unbalance response is a forced (not a
  stability) problem and is outside a linear model about a fixed point.

``oscillator = "pulses"`` is periodic (an impact train) and has no
equilibrium; use ``oscillator = "averaged"`` (the averaged bit-rock law) for a
linear model that includes the flow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .model import ModelConfig, SymbolicModel, build_model
from .parameters import PlantParameters

__all__ = ["OperatingPointError", "Equilibrium", "find_equilibrium", "CYCLIC_STATES", "model_for"]

#: States without a restoring force: they grow linearly in steady drilling.
CYCLIC_STATES = ("bit_angle", "bha_angle", "oscillator_phase")


class OperatingPointError(ValueError):
    """No steady drilling equilibrium exists (or Newton failed); the message says why."""


@dataclass(frozen=True)
class Equilibrium:
    """A steady drilling equilibrium of a :class:`~toolbox.model.SymbolicModel`.

    Attributes
    ----------
    x : ndarray, shape (nx,)
        Equilibrium state in the order of ``state_names`` (cyclic angles at 0).
    u : ndarray, shape (nu,)
        Equilibrium input in the order of ``input_names``.
    y : ndarray, shape (ny,)
        Outputs at the equilibrium.
    p : ndarray, shape (np,)
        Numeric parameter vector used (the model's order).
    params : PlantParameters
        Parameters used (for lateral models: ``eccentricity = 0``, see module docs).
    wob, speed, flow : float
        Weight on bit [N], top-drive speed [rad/s], flow [m^3/s].
    cyclic_states : tuple of str
        States left out of the equations (pure integrators).
    residual : float
        Largest |f_i(x, u, p)| over the non-cyclic states at the solution.
    iterations : int
        Newton iterations used.
    notes : tuple of str
        Modelling decisions applied (e.g. eccentricity set to 0).
    """

    model: SymbolicModel = field(repr=False)
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    p: np.ndarray = field(repr=False)
    params: PlantParameters = field(repr=False)
    wob: float
    speed: float
    flow: float
    cyclic_states: tuple[str, ...]
    residual: float
    iterations: int
    notes: tuple[str, ...] = ()

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.model.state_names

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.model.input_names

    @property
    def output_names(self) -> tuple[str, ...]:
        return self.model.output_names

    def state(self, name: str) -> float:
        """Equilibrium value of a state by name."""
        return float(self.x[self.model.state_index(name)])

    def input(self, name: str) -> float:
        """Equilibrium value of an input by name."""
        return float(self.u[self.model.input_index(name)])

    def output(self, name: str) -> float:
        """Equilibrium value of an output by name."""
        return float(self.y[self.model.output_index(name)])

    def as_dict(self) -> dict:
        """JSON-ready description: operating conditions, states, inputs, outputs (SI)."""
        m = self.model
        return {
            "model": m.name,
            "config": {"coupling": m.config.coupling, "bit_rock": m.config.bit_rock,
                       "string_elements": m.config.string_elements, "top_drive": m.config.top_drive,
                       "bit_dof": m.config.bit_dof, "oscillator": m.config.oscillator},
            "wob": self.wob, "speed": self.speed, "flow": self.flow,
            "states": {n: float(v) for n, v in zip(m.state_names, self.x)},
            "state_units": dict(zip(m.state_names, m.state_units)),
            "inputs": {n: float(v) for n, v in zip(m.input_names, self.u)},
            "input_units": dict(zip(m.input_names, m.input_units)),
            "outputs": {n: float(v) for n, v in zip(m.output_names, self.y)},
            "output_units": dict(zip(m.output_names, m.output_units)),
            "cyclic_states": list(self.cyclic_states),
            "residual": self.residual,
            "notes": list(self.notes),
        }


def model_for(config: ModelConfig | SymbolicModel | None = None, **config_kwargs) -> SymbolicModel:
    """A built model: pass a model through, build one from a config, or from keyword arguments.

    The default (no arguments) is the torsion-only paper pendulum with an ideal speed
    source, ``ModelConfig(coupling="none")``: the plant classical design starts from.
    """
    if isinstance(config, SymbolicModel):
        return config
    if config is None:
        config_kwargs.setdefault("coupling", "none")
        config = ModelConfig(**config_kwargs)
    return _cached_model(config)


_MODEL_CACHE: dict = {}


def _cached_model(config: ModelConfig) -> SymbolicModel:
    if config not in _MODEL_CACHE:
        _MODEL_CACHE[config] = build_model(config)
    return _MODEL_CACHE[config]


def _with_operating(params: PlantParameters, wob, speed, flow) -> PlantParameters:
    changes = {}
    if wob is not None:
        changes["wob"] = float(wob)
    if speed is not None:
        changes["surface_speed"] = float(speed)
    if flow is not None:
        changes["flow_rate"] = float(flow)
    return params.replace(**changes) if changes else params


def find_equilibrium(model: SymbolicModel | ModelConfig | None, params: PlantParameters, *,
                     wob: float | None = None, speed: float | None = None, flow: float | None = None,
                     tol: float = 1e-10, max_iter: int = 50) -> Equilibrium:
    """Steady drilling equilibrium for a WOB, top-drive speed and flow.

    Parameters
    ----------
    model : SymbolicModel or ModelConfig or None
        The plant (``None``: torsion-only pendulum with a speed source).
    params : PlantParameters
        Parameters; ``wob``, ``speed``, ``flow`` override the operating point.
    wob : float, optional
        Weight on bit [N].
    speed : float, optional
        Top-drive speed Omega [rad/s] (the speed input, the speed-loop reference or,
        for a torque-driven top drive, the speed the motor torque must hold).
    flow : float, optional
        Mud flow [m^3/s] (only models with an oscillator have a flow input).
    tol : float
        Convergence tolerance on the scaled residual (each equation divided by the
        norm of its Jacobian row) [-].
    max_iter : int
        Newton iteration limit.

    Returns
    -------
    Equilibrium

    Raises
    ------
    OperatingPointError
        If no equilibrium exists (the motor torque limit is below the steady bit torque,
        a periodic oscillator model) or Newton does not converge.
    ParameterError
        If the operating point is invalid (negative WOB or speed, buckling WOB).
    """
    model = model_for(model)
    cfg = model.config
    if cfg.oscillator == "pulses":
        raise OperatingPointError("oscillator = 'pulses' is an impact train: periodic, no equilibrium; "
                                  "use oscillator = 'averaged' for a linear model with the flow")
    params = _with_operating(params, wob, speed, flow)
    notes: list[str] = []
    if cfg.lateral and params["eccentricity"] > 0.0:
        notes.append(f"eccentricity {params['eccentricity']:g} m set to 0: with unbalance the lateral steady "
                     "state is a forced whirl, not a fixed point; lateral block about the centred static sag")
        params = params.replace(eccentricity=0.0)
    p = model.parameter_vector(params)
    P = params.as_dict()
    x, u, y, residual, it = solve_equilibrium(model, P, p, tol=tol, max_iter=max_iter)
    omega, W, q = float(P['surface_speed']), float(P['wob']), float(P.get('flow_rate', 0.0))
    cyclic = tuple(n for n in model.state_names if n in CYCLIC_STATES)
    return Equilibrium(model=model, x=x, u=u, y=y, p=p, params=params, wob=W, speed=omega, flow=q,
                       cyclic_states=cyclic, residual=residual, iterations=it, notes=tuple(notes))


def _residual_function(model: SymbolicModel, free_idx: tuple[int, ...], unknown_input: int | None) -> ca.Function:
    """``(z, p, u_fixed, omega) -> (g, dg/dz)``, built once per model and cached on it."""
    key = ("operating_point.residual", free_idx, unknown_input)
    cache = model._cache  # the model's own memo of derived CasADi functions
    if key in cache:
        return cache[key]
    z = ca.SX.sym("z", len(free_idx) + (unknown_input is not None))
    p = ca.SX.sym("p", model.p.numel())
    u_fixed = ca.SX.sym("u", model.nu)
    omega = ca.SX.sym("omega")
    xs = [ca.SX(0)] * model.nx
    for k, i in enumerate(free_idx):
        xs[i] = z[k]
    x_expr = ca.vertcat(*xs)
    us = [u_fixed[j] for j in range(model.nu)]
    if unknown_input is not None:
        us[unknown_input] = z[-1]
    u_expr = ca.vertcat(*us) if us else ca.SX(0, 1)
    rhs = model.ode_function()(x_expr, u_expr, p)
    eqs = [rhs[i] for i in free_idx]
    if unknown_input is not None:  # pin the top-drive speed
        eqs.append(x_expr[model.state_index("top_drive_speed")] - omega)
    g = ca.vertcat(*eqs)
    cache[key] = ca.Function("equilibrium_residual", [z, p, u_fixed, omega], [g, ca.jacobian(g, z)])
    return cache[key]


def _initial_guess(model: SymbolicModel, P: dict, omega: float, torque: float) -> np.ndarray:
    """Analytic guess: every node at Omega, every element carrying T_bit(Omega)."""
    N = model.config.string_elements
    x = np.zeros(model.nx)
    for i, (n, unit) in enumerate(zip(model.state_names, model.state_units)):
        if unit == "rad/s" and n not in ("vx", "vy"):
            x[i] = omega
        elif n == "twist" or n.startswith("twist_"):
            x[i] = torque / (N * P["torsional_stiffness"])
        elif n == "tool_twist":
            x[i] = torque / P["tool_stiffness"]
        elif n == "speed_loop_integral":
            x[i] = torque
        elif n == "x":
            L = P["bha_length"]
            k = (P["youngs_modulus"] * P["area_moment"] * math.pi**4 / (2 * L**3)
                 - torque * math.pi**3 / (2 * L**2) - P["wob"] * math.pi**2 / (2 * L))
            x[i] = P["bha_mass"] * P["gravity"] * math.sin(P["inclination"]) / k
    return x


def solve_equilibrium(model: SymbolicModel, P: dict, p: np.ndarray, *, tol: float = 1e-10,
                      max_iter: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    """Newton solve of the steady drilling state for a flat parameter dict and its vector.

    The fast path behind :func:`find_equilibrium` (no parameter validation, no
    eccentricity handling): for sweeps that change ``wob`` / ``surface_speed`` in ``P`` and
    ``p`` directly.  Returns ``(x, u, y, residual, iterations)``; raises
    :class:`OperatingPointError`.
    """
    cfg = model.config
    omega = float(P["surface_speed"])
    W = float(P["wob"])
    q = float(P.get("flow_rate", 0.0))

    from .bitrock import bit_rock_torque
    t_static = float(bit_rock_torque(cfg.bit_rock, omega, P))
    if cfg.top_drive != "speed" and abs(t_static) >= P["motor_torque_limit"] and cfg.oscillator == "off":
        raise OperatingPointError(
            f"no equilibrium at wob = {W:g} N, speed = {omega:g} rad/s: the steady bit torque "
            f"{t_static:.6g} N m exceeds motor_torque_limit = {P['motor_torque_limit']:g} N m "
            "(the top drive cannot hold this speed)")

    # --- unknowns: non-cyclic states (+ motor torque for a torque-driven top drive) -------------
    names = model.state_names
    free_idx = [i for i, n in enumerate(names) if n not in CYCLIC_STATES]
    u_fixed = np.zeros(model.nu)
    unknown_input = None
    for j, n in enumerate(model.input_names):
        if n in ("top_drive_speed", "speed_reference"):
            u_fixed[j] = omega
        elif n == "flow":
            u_fixed[j] = q
        elif n == "motor_torque":
            unknown_input = j
            u_fixed[j] = t_static
        else:  # e.g. an external disturbance torque: zero at the operating point
            u_fixed[j] = 0.0

    x0 = _initial_guess(model, P, omega, t_static)
    G = _residual_function(model, tuple(free_idx), unknown_input)
    args = (ca.DM(p), ca.DM(u_fixed), omega)
    zk = np.concatenate([x0[free_idx], [t_static] if unknown_input is not None else []])
    scaled = math.inf
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - `it` reports the iteration count below
        gk, Jk = (np.asarray(v, float) for v in G(zk, *args))
        gk = gk.ravel()
        scale = np.maximum(np.linalg.norm(Jk, axis=1), 1e-300)
        scaled = float(np.max(np.abs(gk) / scale)) if gk.size else 0.0
        if scaled < tol:
            break
        try:
            step = np.linalg.solve(Jk, -gk)
        except np.linalg.LinAlgError:
            raise OperatingPointError(
                f"no equilibrium found at wob = {W:g} N, speed = {omega:g} rad/s: singular Jacobian "
                "(e.g. the motor torque saturates)") from None
        lam, norm0 = 1.0, np.linalg.norm(gk / scale)
        while lam > 1e-6:
            trial = zk + lam * step
            gt = np.asarray(G(trial, *args)[0], float).ravel()
            if np.all(np.isfinite(gt)) and np.linalg.norm(gt / scale) < (1 - 1e-4 * lam) * norm0:
                break
            lam *= 0.5
        zk = zk + lam * step
    else:
        raise OperatingPointError(f"no equilibrium found at wob = {W:g} N, speed = {omega:g} rad/s: Newton "
                                  f"did not converge in {max_iter} iterations (scaled residual {scaled:.3g})")
    x = np.zeros(model.nx)
    x[free_idx] = zk[:len(free_idx)]
    u = u_fixed.copy()
    if unknown_input is not None:
        u[unknown_input] = zk[-1]
    y = np.asarray(model.output_function()(x, u, p), float).ravel()
    f = model.ode_function()
    residual = float(np.max(np.abs(np.asarray(f(x, u, p), float).ravel()[free_idx])))
    bit = y[model.output_index("bit_speed")]
    if not math.isclose(bit, omega, rel_tol=1e-6, abs_tol=1e-9):
        raise OperatingPointError(f"Newton converged to a state with bit speed {bit:.6g} rad/s != top-drive "
                                  f"speed {omega:g} rad/s: not a steady drilling state")
    if cfg.top_drive != "speed" and "motor_torque" in model.output_names:
        torque = y[model.output_index("motor_torque")]
        if abs(torque) >= P["motor_torque_limit"] * (1 - 1e-9):
            raise OperatingPointError(
                f"no equilibrium at wob = {W:g} N, speed = {omega:g} rad/s: the motor torque saturates at "
                f"{P['motor_torque_limit']:g} N m")
    return x, u, y, residual, it
