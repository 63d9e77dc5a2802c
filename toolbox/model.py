"""The CasADi symbolic model of the lateral-torsional drill string (seed 001).

One symbolic description -- states, inputs, parameters, right-hand side,
outputs -- serves simulation (CasADi integrators), linearisation (exact
Jacobians), estimation and MPC.  Nothing else in the product re-codes the
dynamics.

Equations as implemented (see README.md, "Model", for the derivation and the
deviations from the paper):

Torsion (Eq. 1, third line), with the twist ``tw = phi_td - phi`` as state so
that a time-varying top-drive speed ``Omega(t)`` needs no explicit time::

    tw'        = Omega - phi'
    I_m phi''  = k_t tw + c_t (Omega - phi') - T_bit(phi') + T_lat

Lateral (Eq. 1, first two lines) in Cartesian coordinates ``z = x + i y``
(regular at r = 0; projected on e_r, e_theta it is Eq. 1)::

    m_t z'' = -c_h |z'| z' - k(phi') z + m_t g sin(alpha) e_x
              + m_t e (phi'^2 - i phi'') e^{i phi} - F_n e_r - F_fat e_theta

with ``F_n = k_s w softplus((r - r_c)/w)`` (a smoothed Heaviside step of
width ``w = contact_width``) and ``F_fat = mu tanh(v_rel/V_ref) F_n``.

Coupling: ``none`` (torsion alone), ``one-way`` (lateral driven by the
torsion, ``T_lat = 0``) or ``two-way`` (``T_lat`` of Eq. 9 acts on the string).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .parameters import PlantParameters, tucker_wang_torque

__all__ = ["COUPLINGS", "ModelConfig", "SymbolicModel", "build_model", "softplus"]

COUPLINGS = ("none", "one-way", "two-way")

# Regularisations that keep the right-hand side smooth at r = 0 and |v| = 0.  They are
# far below every physical scale of the problem (clearance 22.5 mm, whirl speeds ~1 m/s).
_RADIUS_EPS = 1e-9     # m: r = sqrt(x^2 + y^2 + eps^2)
_SPEED_EPS = 1e-9      # m/s: |v| = sqrt(vx^2 + vy^2 + eps^2) in the fluid drag


def softplus(s):
    """log(1 + exp(s)), overflow-free; smooth for CasADi (its derivative is the logistic)."""
    return ca.fmax(s, 0) + ca.log1p(ca.exp(-ca.fabs(s)))


@dataclass(frozen=True)
class ModelConfig:
    """Structural choices of the model (what is symbolic parameter vs. structure).

    Parameters
    ----------
    coupling : {"none", "one-way", "two-way"}
        ``none``: torsional pendulum only (2 states).  ``one-way``: the lateral
        BHA is driven by the torsion, but exerts no torque back (T_lat = 0).
        ``two-way``: Eq. 9's T_lat acts on the string.
    """

    coupling: str = "two-way"

    def __post_init__(self) -> None:
        if self.coupling not in COUPLINGS:
            raise ValueError(f"coupling = {self.coupling!r}: must be one of {', '.join(COUPLINGS)}")

    @property
    def lateral(self) -> bool:
        return self.coupling != "none"


@dataclass(frozen=True)
class SymbolicModel:
    """A plain symbolic description: ``x' = f(x, u, p)``, ``y = h(x, u, p)``.

    Attributes
    ----------
    x, u, p : casadi.SX
        Column vectors of states (nx), inputs (nu) and parameters (np).
    rhs, y : casadi.SX
        Right-hand side (nx) and outputs (ny).
    state_names, input_names, parameter_names, output_names : tuple of str
    state_units, input_units, output_units : tuple of str
    """

    name: str
    config: ModelConfig
    x: ca.SX
    u: ca.SX
    p: ca.SX
    rhs: ca.SX
    y: ca.SX
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    parameter_names: tuple[str, ...]
    output_names: tuple[str, ...]
    output_units: tuple[str, ...]
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def nx(self) -> int:
        return self.x.numel()

    @property
    def nu(self) -> int:
        return self.u.numel()

    @property
    def ny(self) -> int:
        return self.y.numel()

    def ode_function(self) -> ca.Function:
        """``f(x, u, p) -> x'`` as a CasADi Function."""
        if "f" not in self._cache:
            self._cache["f"] = ca.Function("f", [self.x, self.u, self.p], [self.rhs], ["x", "u", "p"], ["xdot"])
        return self._cache["f"]

    def output_function(self) -> ca.Function:
        """``h(x, u, p) -> y`` as a CasADi Function."""
        if "h" not in self._cache:
            self._cache["h"] = ca.Function("h", [self.x, self.u, self.p], [self.y], ["x", "u", "p"], ["y"])
        return self._cache["h"]

    def jacobian_functions(self) -> ca.Function:
        """``(x, u, p) -> (A, B, C, D)``: exact Jacobians of f and h."""
        if "jac" not in self._cache:
            A = ca.jacobian(self.rhs, self.x)
            B = ca.jacobian(self.rhs, self.u)
            C = ca.jacobian(self.y, self.x)
            D = ca.jacobian(self.y, self.u)
            self._cache["jac"] = ca.Function("jac", [self.x, self.u, self.p], [A, B, C, D],
                                             ["x", "u", "p"], ["A", "B", "C", "D"])
        return self._cache["jac"]

    def parameter_vector(self, params: PlantParameters) -> np.ndarray:
        """Numeric parameter vector in the order of :attr:`parameter_names`."""
        values = params.as_dict()
        return np.array([values[n] for n in self.parameter_names], dtype=float)

    def state_index(self, name: str) -> int:
        return _index(self.state_names, name, "state")

    def output_index(self, name: str) -> int:
        return _index(self.output_names, name, "output")

    def input_index(self, name: str) -> int:
        return _index(self.input_names, name, "input")

    def rest_state(self) -> np.ndarray:
        """The paper's initial condition: string untwisted, bit at rest, BHA centred at rest."""
        return np.zeros(self.nx)


def _index(names: tuple[str, ...], name: str, kind: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"unknown {kind} '{name}' (known: {', '.join(names)})") from None


def build_model(config: ModelConfig | None = None, parameter_names: tuple[str, ...] | None = None) -> SymbolicModel:
    """Build the symbolic seed-001 plant.

    Parameters
    ----------
    config : ModelConfig, optional
        Structural choices; default two-way coupling.
    parameter_names : tuple of str, optional
        Names of the symbolic parameters, default those of the ``seed001`` preset.
        Every physical constant is a symbol, so a sweep never rebuilds the model.

    Returns
    -------
    SymbolicModel
    """
    config = config or ModelConfig()
    if parameter_names is None:
        from .parameters import seed001
        parameter_names = tuple(seed001().names())
    p = ca.SX.sym("p", len(parameter_names))
    P = {name: p[i] for i, name in enumerate(parameter_names)}

    twist = ca.SX.sym("twist")
    bit_speed = ca.SX.sym("bit_speed")
    omega_td = ca.SX.sym("top_drive_speed")
    u = omega_td

    T_bit = tucker_wang_torque(bit_speed, P["wob"], P["b0"], P["b1"], P["b2"], P["b3"])
    surface_torque = P["torsional_stiffness"] * twist + P["torsional_damping"] * (omega_td - bit_speed)

    states = [twist, bit_speed]
    names = ["twist", "bit_speed"]
    units = ["rad", "rad/s"]
    out: list[tuple[str, str, ca.SX]] = [
        ("bit_speed", "rad/s", bit_speed),
        ("twist", "rad", twist),
        ("top_drive_speed", "rad/s", omega_td),
        ("surface_torque", "N m", surface_torque),
        ("bit_torque", "N m", T_bit),
    ]

    if not config.lateral:
        accel = (surface_torque - T_bit) / P["string_inertia"]
        rhs = ca.vertcat(omega_td - bit_speed, accel)
        out.append(("lateral_torque", "N m", ca.SX(0)))
    else:
        phi = ca.SX.sym("bit_angle")
        x, y, vx, vy = ca.SX.sym("x"), ca.SX.sym("y"), ca.SX.sym("vx"), ca.SX.sym("vy")
        states += [phi, x, y, vx, vy]
        names += ["bit_angle", "x", "y", "vx", "vy"]
        units += ["rad", "m", "m", "m/s", "m/s"]

        m_t, e = P["bha_mass"], P["eccentricity"]
        L, R_co = P["bha_length"], 0.5 * P["bha_outer_diameter"]
        c_h = P["hydraulic_damping"]
        r = ca.sqrt(x**2 + y**2 + _RADIUS_EPS**2)
        speed = ca.sqrt(vx**2 + vy**2 + _SPEED_EPS**2)
        er_x, er_y = x / r, y / r
        v_theta = (x * vy - y * vx) / r                       # r theta'
        width = P["contact_width"]
        F_n = P["contact_stiffness"] * width * softplus((r - P["radial_clearance"]) / width)
        v_rel = bit_speed * R_co + v_theta                      # contact-point slip speed (Eq. 7)
        F_fat = P["wall_friction"] * ca.tanh(v_rel / P["friction_velocity"]) * F_n
        k_lat = (P["youngs_modulus"] * P["area_moment"] * math.pi**4 / (2 * L**3)
                 - T_bit * math.pi**3 / (2 * L**2) - P["wob"] * math.pi**2 / (2 * L))
        cphi, sphi = ca.cos(phi), ca.sin(phi)

        # Eq. 9, written without 1/r: r' sin(phi-theta) - r theta' cos(phi-theta) = vx sin(phi) - vy cos(phi).
        cos_rel = (cphi * x + sphi * y) / r                     # cos(phi - theta)
        sin_rel = (sphi * x - cphi * y) / r                     # sin(phi - theta)
        T_lat_eq9 = (-c_h * speed * e * (vx * sphi - vy * cphi)
                     - F_n * e * sin_rel
                     - F_fat * (R_co - e * cos_rel))
        T_lat = T_lat_eq9 if config.coupling == "two-way" else ca.SX(0)

        accel = (surface_torque - T_bit + T_lat) / P["string_inertia"]
        g_x = P["gravity"] * ca.sin(P["inclination"])
        # Unbalance: m_t e (phi'^2 - i phi'') e^{i phi}  (m_t in both lines; seeds README item 6).
        ax = (-c_h * speed * vx - k_lat * x + m_t * g_x + m_t * e * (bit_speed**2 * cphi + accel * sphi)
              - F_n * er_x + F_fat * er_y) / m_t
        ay = (-c_h * speed * vy - k_lat * y + m_t * e * (bit_speed**2 * sphi - accel * cphi)
              - F_n * er_y - F_fat * er_x) / m_t
        rhs = ca.vertcat(omega_td - bit_speed, accel, bit_speed, vx, vy, ax, ay)
        r_true = ca.sqrt(x**2 + y**2)
        out += [
            ("lateral_torque", "N m", T_lat),
            ("x", "m", x),
            ("y", "m", y),
            ("radial_displacement", "m", r_true),
            ("whirl_angle", "rad", ca.atan2(y, x)),
            ("contact_force", "N", F_n),
            ("friction_force", "N", F_fat),
            ("lateral_stiffness", "N/m", k_lat),
            ("slip_velocity", "m/s", v_rel),
        ]

    x_vec = ca.vertcat(*states)
    return SymbolicModel(
        name=f"seed001-{config.coupling}",
        config=config,
        x=x_vec, u=ca.vertcat(u), p=p, rhs=rhs,
        y=ca.vertcat(*[o[2] for o in out]),
        state_names=tuple(names), state_units=tuple(units),
        input_names=("top_drive_speed",), input_units=("rad/s",),
        parameter_names=tuple(parameter_names),
        output_names=tuple(o[0] for o in out), output_units=tuple(o[1] for o in out),
    )
