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

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .parameters import PlantParameters

if TYPE_CHECKING:
    from .drillstring import FieldString, LumpedFriction

__all__ = ["COUPLINGS", "ModelConfig", "SymbolicModel", "build_model", "softplus", "ModelBuilder", "StringParts",
           "add_top_drive", "add_string", "add_bit_and_tool", "add_oscillator", "bit_torque_expr", "add_lateral_bha",
           "finish_top_drive", "model_name", "input_as_parameter"]

COUPLINGS = ("none", "one-way", "two-way")

# Regularisations that keep the right-hand side smooth at r = 0 and |v| = 0.  They are
# far below every physical scale of the problem (clearance 22.5 mm, whirl speeds ~1 m/s).
_RADIUS_EPS = 1e-9     # m: r = sqrt(x^2 + y^2 + eps^2)
_SPEED_EPS = 1e-9      # m/s: |v| = sqrt(vx^2 + vy^2 + eps^2) in the fluid drag


def softplus(s):
    """log(1 + exp(s)), overflow-free; smooth for CasADi (its derivative is the logistic)."""
    return ca.fmax(s, 0) + ca.log1p(ca.exp(-ca.fabs(s)))


TOP_DRIVES = ("speed", "torque", "speed-loop")
OSCILLATOR_MODES = ("off", "pulses", "averaged", "tabulated")


@dataclass(frozen=True)
class ModelConfig:
    """Structural choices of the model (everything numeric is a symbolic parameter instead).

    Parameters
    ----------
    coupling : {"none", "one-way", "two-way"}
        ``none``: torsion only.  ``one-way``: the lateral BHA is driven by the torsion
        but exerts no torque back (T_lat = 0).  ``two-way``: Eq. 9's T_lat acts on the BHA.
    bit_rock : {"tucker-wang", "stribeck"}
        Bit-rock law (toolbox/bitrock.py).
    string_elements : int
        ``1``: the paper's pendulum (inertia I_m = I_BHA + I_pipe/3, spring k_t).
        ``N > 1``: the pipe lumped into N springs ``N k_t`` and N nodes of inertia ``I_pipe/N``
        (the bottom node ``I_pipe/(2N) + I_BHA``), with Rayleigh damping ``a M + b K``
        (``rayleigh_inertia``, ``rayleigh_stiffness``) scaled to ``torsional_damping``.
    top_drive : {"speed", "torque", "speed-loop"}
        ``speed``: ideal speed source, input ``top_drive_speed`` (the paper).  ``torque``:
        top-drive inertia driven by input ``motor_torque`` (saturated at the limit).
        ``speed-loop``: the same with a built-in PI speed loop, input ``speed_reference``.
    bit_dof : bool
        Add a bit + bit-sub inertia below the BHA, linked by the tool's spring and damper.
    oscillator : {"off", "pulses", "averaged", "tabulated"}
        Hydraulic torsional oscillator: ``pulses`` resolves each impact (phase state,
        needs ``bit_dof``); ``averaged`` replaces the bit-rock law by its average over the
        impact-induced dither (toolbox/averaged.py); ``tabulated`` uses a bit-torque law passed
        to :func:`build_model` as ``bit_torque_law`` (e.g. a B-spline table of the averaged law,
        controllers/prediction.py).  All add the input ``flow`` [m^3/s].
    disturbance_input : bool
        Add the input ``bit_torque_disturbance`` [N m], an external torque on the bit (positive
        in the drilling direction): e.g. an oscillator torque for frequency responses.
    string : toolbox.drillstring.FieldString, optional
        A field string from its sections in its well (docs/field-plant.md): elements of at most
        ``string.element_length``, material and mud damping, soft-string contact friction, and the
        hook's WOB less the drag at the bit.  ``string_elements`` then follows from the string.
    lumped_friction : toolbox.drillstring.LumpedFriction, optional
        Only for a lumped string (``string = None``): a field string's soft-string contact friction (and the
        hook's WOB less the axial drag at the bit) on the ``string_elements`` nodes, each row's friction handed
        to the coarse nodes that bracket it along the compliance (:func:`toolbox.drillstring.lumped_friction`):
        a design model's along-string friction (docs/robustness.md).  Its normal forces are the field plant's at
        the design point (constants, like the geometry); the friction factors and the Stribeck law stay
        symbolic parameters.
    """

    coupling: str = "two-way"
    bit_rock: str = "tucker-wang"
    string_elements: int = 1
    top_drive: str = "speed"
    bit_dof: bool = False
    oscillator: str = "off"
    disturbance_input: bool = False
    string: "FieldString | None" = None
    lumped_friction: "LumpedFriction | None" = None

    def __post_init__(self) -> None:
        from .bitrock import BIT_ROCK_LAWS
        if self.lumped_friction is not None and (self.string is not None
                                                 or self.lumped_friction.n_elements != self.string_elements):
            raise ValueError("lumped_friction is for a lumped string of its own elements (lumped onto "
                             f"{self.lumped_friction.n_elements}, string_elements = {self.string_elements}"
                             f"{', and a field string is set' if self.string is not None else ''})")
        if self.string is not None:
            n = self.string.discretise().n_elements
            if self.string_elements not in (1, n):
                raise ValueError(f"string_elements = {self.string_elements}: a field string sets its own elements "
                                 f"({n} for '{self.string.name}'; change its element_length instead)")
            object.__setattr__(self, "string_elements", n)
        if self.coupling not in COUPLINGS:
            raise ValueError(f"coupling = {self.coupling!r}: must be one of {', '.join(COUPLINGS)}")
        if self.bit_rock not in BIT_ROCK_LAWS:
            raise ValueError(f"bit_rock = {self.bit_rock!r}: must be one of {', '.join(BIT_ROCK_LAWS)}")
        if not (isinstance(self.string_elements, int) and self.string_elements >= 1):
            raise ValueError(f"string_elements = {self.string_elements!r}: must be an integer >= 1")
        if self.top_drive not in TOP_DRIVES:
            raise ValueError(f"top_drive = {self.top_drive!r}: must be one of {', '.join(TOP_DRIVES)}")
        if self.oscillator not in OSCILLATOR_MODES:
            raise ValueError(f"oscillator = {self.oscillator!r}: must be one of {', '.join(OSCILLATOR_MODES)}")
        if self.oscillator == "pulses" and not self.bit_dof:
            raise ValueError("oscillator = 'pulses' needs bit_dof = True: the tool's impacts are internal "
                             "torques between bit and BHA and cancel on a single rigid body")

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
    added_parameters: tuple[str, ...] = ()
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
            self._cache["jac"] = ca.Function("jacobians", [self.x, self.u, self.p], [A, B, C, D],
                                             ["x", "u", "p"], ["A", "B", "C", "D"])
        return self._cache["jac"]

    def parameter_vector(self, params: PlantParameters, **added: float) -> np.ndarray:
        """Numeric parameter vector in the order of :attr:`parameter_names`; ``added`` sets
        :attr:`added_parameters` by name (default 0)."""
        unknown = set(added) - set(self.added_parameters)
        if unknown:
            raise KeyError(f"{', '.join(sorted(unknown))}: not an added parameter of '{self.name}' "
                           f"(added: {', '.join(self.added_parameters) or 'none'})")
        values = {**params.as_dict(), **{n: 0.0 for n in self.added_parameters}, **added}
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

    def default_input(self, params: dict) -> np.ndarray:
        """Constant input from the operating point: speed (or speed reference) and flow.

        For a torque-driven top drive the default motor torque is the steady bit torque at
        ``surface_speed`` (what holds the string at that speed once it gets there).
        """
        from .bitrock import bit_rock_torque
        values = []
        for name in self.input_names:
            if name in ("top_drive_speed", "speed_reference"):
                values.append(params["surface_speed"])
            elif name == "flow":
                values.append(params.get("flow_rate", 0.0))
            elif name == "bit_torque_disturbance":
                values.append(0.0)
            elif name == "motor_torque":
                values.append(float(bit_rock_torque(self.config.bit_rock, float(params["surface_speed"]), params)))
            else:  # pragma: no cover - every input above has a default
                raise KeyError(f"no default for input '{name}'")
        return np.array(values, dtype=float)


def input_as_parameter(model: SymbolicModel, name: str) -> SymbolicModel:
    """The same model with the input ``name`` made its last parameter (an estimate held over a horizon).

    The expressions are the model's own with the input's symbol substituted (``casadi.substitute``): no
    dynamics are written again.  The parameter defaults to 0 in :meth:`SymbolicModel.parameter_vector`
    (the model without it), and its name is listed in :attr:`SymbolicModel.added_parameters`.
    """
    i = model.input_index(name)
    sym = ca.SX.sym(name)
    keep = [j for j in range(model.nu) if j != i]
    rhs, y = (ca.substitute(e, model.u[i], sym) for e in (model.rhs, model.y))
    return dataclasses.replace(
        model, u=ca.vertcat(*[model.u[j] for j in keep]), p=ca.vertcat(model.p, sym), rhs=rhs, y=y,
        input_names=tuple(model.input_names[j] for j in keep), input_units=tuple(model.input_units[j] for j in keep),
        parameter_names=model.parameter_names + (name,), added_parameters=model.added_parameters + (name,),
        _cache={})


def _index(names: tuple[str, ...], name: str, kind: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"unknown {kind} '{name}' (known: {', '.join(names)})") from None


class ModelBuilder:
    """Holds the states, inputs, outputs and parameters while subsystem builders add to them.

    Subsystems (:func:`add_top_drive`, :func:`add_string`, :func:`add_bit_and_tool`,
    :func:`add_oscillator`, :func:`add_lateral_bha`, :func:`finish_top_drive`) declare their states
    and inputs here in the order they are called, and set right-hand sides and outputs;
    :meth:`symbolic_model` assembles the :class:`SymbolicModel`.  :func:`build_model` composes
    them into today's configurations; a reduced model (an estimator's, an MPC's) can compose
    others from the same pieces.
    """

    def __init__(self, parameter_names: tuple[str, ...]):
        self.parameter_names = tuple(parameter_names)
        self.p = ca.SX.sym("p", len(self.parameter_names))
        self.P = {name: self.p[i] for i, name in enumerate(self.parameter_names)}
        self.states: list[ca.SX] = []
        self.state_names: list[str] = []
        self.state_units: list[str] = []
        self.rhs: list[ca.SX] = []
        self.inputs: list[tuple[str, str, ca.SX]] = []
        self.outputs: list[tuple[str, str, ca.SX]] = []
        self.extra_outputs: list[tuple[str, str, ca.SX]] = []   # a subsystem's own (the field string's)

    def state(self, name: str, unit: str) -> ca.SX:
        sym = ca.SX.sym(name)
        self.states.append(sym)
        self.state_names.append(name)
        self.state_units.append(unit)
        self.rhs.append(ca.SX(0))  # set by set_rhs
        return sym

    def set_rhs(self, sym: ca.SX, expr) -> None:
        self.rhs[self.state_names.index(sym.name())] = expr

    def input(self, name: str, unit: str) -> ca.SX:
        sym = ca.SX.sym(name)
        self.inputs.append((name, unit, sym))
        return sym

    def symbolic_model(self, name: str, config: "ModelConfig") -> SymbolicModel:
        out = self.outputs
        return SymbolicModel(
            name=name, config=config,
            x=ca.vertcat(*self.states), u=ca.vertcat(*[i[2] for i in self.inputs]), p=self.p,
            rhs=ca.vertcat(*self.rhs), y=ca.vertcat(*[o[2] for o in out]),
            state_names=tuple(self.state_names), state_units=tuple(self.state_units),
            input_names=tuple(i[0] for i in self.inputs), input_units=tuple(i[1] for i in self.inputs),
            parameter_names=self.parameter_names,
            output_names=tuple(o[0] for o in out), output_units=tuple(o[1] for o in out),
        )


@dataclass(frozen=True)
class StringParts:
    """What :func:`add_string` gives the other subsystems (SX expressions)."""

    twists: list
    speeds: list
    node_inertia: list
    element_torque: list
    frame_damping: list
    surface_torque: ca.SX
    total_twist: ca.SX

    @property
    def bha_speed(self) -> ca.SX:
        return self.speeds[-1]


def add_top_drive(b: ModelBuilder, config: "ModelConfig") -> tuple[ca.SX, ca.SX | None]:
    """The top drive's input (and its speed state unless it is the ideal speed source): ``(omega_td, command)``."""
    if config.top_drive == "speed":
        return b.input("top_drive_speed", "rad/s"), None
    command = b.input("motor_torque" if config.top_drive == "torque" else "speed_reference",
                      "N m" if config.top_drive == "torque" else "rad/s")
    return b.state("top_drive_speed", "rad/s"), command


def add_string(b: ModelBuilder, config: "ModelConfig", omega_td) -> StringParts:
    """The drill string: N twists and N node speeds (node N is the BHA), springs, inertias and damping."""
    if config.string is not None:
        return add_field_string(b, config, omega_td)
    P, N = b.P, config.string_elements
    k_e = N * P["torsional_stiffness"]
    twists, speeds = _string_states(b, config)
    node_speed = [omega_td] + speeds
    if N == 1:
        node_inertia = [P["string_inertia"]]
        c_e = P["torsional_damping"]
        frame_damping = [ca.SX(0)]
    else:
        I_p = 3.0 * (P["string_inertia"] - P["bha_inertia"])
        node_inertia = [I_p / N] * (N - 1) + [I_p / (2 * N) + P["bha_inertia"]]
        # Rayleigh damping C = a M + b K, the split behind c_t = 0.35 I_m + 0.06 k_t, scaled so
        # that it follows `torsional_damping`: relative dampers b k_e across each element and
        # dampers a J_j from each node to the top-drive frame (like c_t (phi' - Omega) for N = 1).
        # All-relative dampers N c_t would over-damp every mode above the first.
        a, bb = P["rayleigh_inertia"], P["rayleigh_stiffness"]
        scale = P["torsional_damping"] / (a * P["string_inertia"] + bb * P["torsional_stiffness"])
        c_e = scale * bb * k_e
        frame_damping = [scale * a * node_inertia[j] * (omega_td - speeds[j]) for j in range(N)]
    element_torque = [k_e * twists[j] + c_e * (node_speed[j] - node_speed[j + 1]) for j in range(N)]
    for j in range(N):
        b.set_rhs(twists[j], node_speed[j] - node_speed[j + 1])
    # String torque at the surface: the top element plus the frame dampers' reaction (N > 1).
    surface_torque = element_torque[0] + (sum(frame_damping[1:], frame_damping[0]) if N > 1 else 0)
    total_twist = twists[0] if N == 1 else sum(twists[1:], twists[0])
    if config.lumped_friction is not None:
        # The borehole's reaction on the nodes (not the top drive's frame): node 0's loads the top drive.
        friction = _lumped_friction(b, config, node_speed)
        frame_damping = [frame_damping[j] - friction[j + 1] for j in range(N)]
        surface_torque = surface_torque + friction[0]
    return StringParts(twists, speeds, node_inertia, element_torque, frame_damping, surface_torque, total_twist)


def _lumped_friction(b: ModelBuilder, config: "ModelConfig", node_speed: list) -> list:
    """The lumped contact friction on the N + 1 nodes of a lumped string [N m, opposing each node's speed].

    Sets ``b.P["wob"]`` to the WOB at the bit and adds the outputs ``bit_wob`` and ``string_friction_torque`` (the
    contact friction alone: the lumped string has no absolute mud drag).
    """
    from .drillstring import axial_drag
    P, lf = b.P, config.lumped_friction

    def mu_normal(cased, open_hole):
        return P["friction_factor_cased"] * cased + P["friction_factor_open_hole"] * open_hole
    friction = [ca.SX(0)] * len(node_speed)
    for j, radius, cased, open_hole in lf.groups:
        friction[j] = friction[j] + contact_friction_torque(P, mu_normal(cased, open_hole), 1.0, radius, node_speed[j])
    drag = sum(axial_drag(P, mu_normal(c, o), r) for r, c, o in lf.drag)
    bit_wob = ca.fmax(P["wob"] - drag, 0)
    b.P = {**P, "wob": bit_wob}
    b.extra_outputs += [("bit_wob", "N", bit_wob), ("string_friction_torque", "N m", sum(friction[1:], friction[0]))]
    return friction


def _string_states(b: ModelBuilder, config: "ModelConfig") -> tuple[list, list]:
    N = config.string_elements
    twists, speeds = [], []
    for j in range(1, N + 1):
        twists.append(b.state("twist" if N == 1 else f"twist_{j}", "rad"))
        if j == N:
            speeds.append(b.state("bha_speed" if config.bit_dof else "bit_speed", "rad/s"))
        else:
            speeds.append(b.state(f"pipe_speed_{j}", "rad/s"))
    return twists, speeds


def contact_friction_torque(P: dict, normal, mu_kinetic, radius: float, speed):
    """Torque [N m] on a pipe turning at ``speed`` [rad/s] pressed on the wall with ``normal`` [N].

    The friction force ``mu(|v|) N`` opposes the contact's slip velocity (tangential ``r omega``,
    axial the rate of penetration); its tangential share ``r omega / |v|`` is a smooth sign, with
    ``string_friction_velocity`` regularising it at rest.  Stribeck: ``mu(v) = mu_k (1 + (ratio - 1)
    exp(-|v| / v_s))``.
    """
    v_t = radius * speed
    v = ca.sqrt(v_t**2 + P["rate_of_penetration"]**2 + P["string_friction_velocity"]**2)
    mu = mu_kinetic * (1 + (P["static_friction_ratio"] - 1) * ca.exp(-v / P["string_stribeck_velocity"]))
    return mu * normal * radius * v_t / v


def add_field_string(b: ModelBuilder, config: "ModelConfig", omega_td) -> StringParts:
    """A field string (toolbox.drillstring): its elements, material and mud damping, contact friction.

    Node j's external torque (``frame_damping[j]`` of :class:`StringParts`, here the borehole's
    reaction, not the top drive's) is minus its contact friction and its mud drag; the top node's
    share (half the top element) loads the top drive and so enters ``surface_torque``.  After this
    call ``b.P["wob"]`` is the WOB at the bit (the hook's less the drag), for every subsystem below.
    """
    from .drillstring import soft_string
    P, el = b.P, config.string.discretise()
    N = el.n_elements
    twists, speeds = _string_states(b, config)
    node_speed = [omega_td] + speeds
    contact = soft_string(el, P)
    damper = [2 * P["material_damping_ratio"] * k / el.first_mode for k in el.stiffness]
    element_torque = [el.stiffness[j] * twists[j] + damper[j] * (node_speed[j] - node_speed[j + 1]) for j in range(N)]
    load = [-P["mud_viscosity"] * el.node_couette[j] * node_speed[j] for j in range(N + 1)]
    # The friction torque is linear in mu_k N: the rows that load one node at one radius add up before
    # the (nonlinear in speed) law is evaluated, once per node and radius.
    pressed: dict[tuple[int, float], object] = {}
    for i, (n, mu) in enumerate(zip(contact["normal"], contact["mu"])):
        for j in np.flatnonzero(el.ss_node_share[i]):
            key = (int(j), float(el.ss_radius[i]))
            pressed[key] = pressed.get(key, 0) + el.ss_node_share[i, j] * mu * n
    for (j, radius), mu_n in pressed.items():
        load[j] = load[j] - contact_friction_torque(P, mu_n, 1.0, radius, node_speed[j])
    for j in range(N):
        b.set_rhs(twists[j], node_speed[j] - node_speed[j + 1])
    b.P = {**P, "wob": contact["bit_wob"]}
    b.extra_outputs += [("bit_wob", "N", contact["bit_wob"]), ("hook_load", "N", contact["hook_load"]),
                       ("string_friction_torque", "N m", -sum(load[1:], load[0]))]
    return StringParts(twists, speeds, list(el.node_inertia), element_torque, load[1:],
                       element_torque[0] - load[0], sum(twists[1:], twists[0]))


def add_bit_and_tool(b: ModelBuilder, config: "ModelConfig", bha_speed) -> tuple[ca.SX, ca.SX | None]:
    """The bit below the tool (with ``bit_dof``): ``(bit_speed, tool_torque)``; else the BHA is the bit."""
    if not config.bit_dof:
        return bha_speed, None
    P = b.P
    tool_twist = b.state("tool_twist", "rad")
    bit_speed = b.state("bit_speed", "rad/s")
    tool_torque = P["tool_stiffness"] * tool_twist + P["tool_damping"] * (bha_speed - bit_speed)
    b.set_rhs(tool_twist, bha_speed - bit_speed)
    return bit_speed, tool_torque


def add_oscillator(b: ModelBuilder, config: "ModelConfig", flow, oscillator_tool):
    """The tool's impact torque (``pulses``: a phase state at the impact frequency f(q)); 0 otherwise."""
    if config.oscillator != "pulses":
        return ca.SX(0)
    from .averaged import effective_flow
    from .oscillator import impact_frequency_expr, impact_torque_expr
    # The tool's closure is singular at q = 0: below 0.1 L/s its torque fades to zero
    # (toolbox/averaged.py, OSCILLATOR_MIN_FLOW).  Impacts: +T on the bit, -T on the BHA.
    q_eff, gate = effective_flow(flow)
    phase = b.state("oscillator_phase", "cycles")
    b.set_rhs(phase, impact_frequency_expr(oscillator_tool, q_eff))
    return gate * impact_torque_expr(oscillator_tool, phase, q_eff)


def bit_torque_expr(b: ModelBuilder, config: "ModelConfig", bit_speed, flow, oscillator_tool, bit_torque_law=None):
    """The bit-rock torque at the bit: the law, its average over the oscillator's dither, or a given law."""
    if config.oscillator == "averaged":
        from .averaged import averaged_bit_torque_expr
        return averaged_bit_torque_expr(config.bit_rock, bit_speed, b.P, flow, oscillator_tool)
    if config.oscillator == "tabulated":
        return bit_torque_law(config.bit_rock, bit_speed, b.P, flow)
    from .bitrock import bit_rock_torque
    return bit_rock_torque(config.bit_rock, bit_speed, b.P)


def add_lateral_bha(b: ModelBuilder, config: "ModelConfig", bha_speed, T_bit):
    """The Jeffcott-rotor BHA (Eq. 1-9) in Cartesian coordinates.

    Returns ``(T_lat, finish, outputs)``: the lateral torque on the BHA (Eq. 9; 0 unless two-way),
    a function ``finish(bha_accel)`` that sets the lateral accelerations once the BHA's angular
    acceleration is known (the unbalance couples them), and the lateral outputs.
    """
    P = b.P
    phi = b.state("bha_angle" if config.bit_dof else "bit_angle", "rad")
    x, y = b.state("x", "m"), b.state("y", "m")
    vx, vy = b.state("vx", "m/s"), b.state("vy", "m/s")
    b.set_rhs(phi, bha_speed)
    b.set_rhs(x, vx)
    b.set_rhs(y, vy)
    m_t, e = P["bha_mass"], P["eccentricity"]
    L, R_co = P["bha_length"], 0.5 * P["bha_outer_diameter"]
    c_h = P["hydraulic_damping"]
    r = ca.sqrt(x**2 + y**2 + _RADIUS_EPS**2)
    speed = ca.sqrt(vx**2 + vy**2 + _SPEED_EPS**2)
    er_x, er_y = x / r, y / r
    v_theta = (x * vy - y * vx) / r                       # r theta'
    width = P["contact_width"]
    F_n = P["contact_stiffness"] * width * softplus((r - P["radial_clearance"]) / width)
    v_rel = bha_speed * R_co + v_theta                      # contact-point slip speed (Eq. 7)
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

    def finish(bha_accel) -> None:
        g_x = P["gravity"] * ca.sin(P["inclination"])
        # Unbalance: m_t e (phi'^2 - i phi'') e^{i phi}  (m_t in both lines; seeds README item 6).
        ax = (-c_h * speed * vx - k_lat * x + m_t * g_x + m_t * e * (bha_speed**2 * cphi + bha_accel * sphi)
              - F_n * er_x + F_fat * er_y) / m_t
        ay = (-c_h * speed * vy - k_lat * y + m_t * e * (bha_speed**2 * sphi - bha_accel * cphi)
              - F_n * er_y - F_fat * er_x) / m_t
        b.set_rhs(vx, ax)
        b.set_rhs(vy, ay)

    outputs = [
        ("x", "m", x),
        ("y", "m", y),
        ("radial_displacement", "m", ca.sqrt(x**2 + y**2)),
        ("whirl_angle", "rad", ca.atan2(y, x)),
        ("contact_force", "N", F_n),
        ("friction_force", "N", F_fat),
        ("lateral_stiffness", "N/m", k_lat),
        ("slip_velocity", "m/s", v_rel),
    ]
    return T_lat, finish, outputs


def finish_top_drive(b: ModelBuilder, config: "ModelConfig", omega_td, command, surface_torque) -> list:
    """The top drive's dynamics (motor torque limited; the speed loop's PI with anti-windup); its outputs."""
    if config.top_drive == "speed":
        return []
    P = b.P
    limit = P["motor_torque_limit"]
    if config.top_drive == "torque":
        demand = command
    else:
        integral = b.state("speed_loop_integral", "N m")
        error = command - omega_td
        demand = P["speed_loop_gain"] * error + integral
    motor_torque = ca.fmin(ca.fmax(demand, -limit), limit)
    if config.top_drive == "speed-loop":
        # Back-calculation anti-windup with a 0.1 s time constant.
        b.set_rhs(integral, P["speed_loop_integral_gain"] * error + (motor_torque - demand) / 0.1)
    b.set_rhs(omega_td, (motor_torque - surface_torque) / P["top_drive_inertia"])
    return [("motor_torque", "N m", motor_torque)]


def model_name(config: "ModelConfig") -> str:
    return "-".join(filter(None, [
        "seed001" if config.string is None else config.string.name, config.coupling,
        None if config.bit_rock == "tucker-wang" else config.bit_rock,
        None if config.string_elements == 1 or config.string is not None else f"N{config.string_elements}",
        None if config.lumped_friction is None else f"friction-{config.lumped_friction.string}",
        None if config.top_drive == "speed" else f"td-{config.top_drive}",
        "bit" if config.bit_dof else None,
        "dist" if config.disturbance_input else None,
        None if config.oscillator == "off" else f"osc-{config.oscillator}"]))


def build_model(config: ModelConfig | None = None, parameter_names: tuple[str, ...] | None = None,
                oscillator_tool=None, bit_torque_law=None) -> SymbolicModel:
    """Build the symbolic plant by composing the subsystem builders.

    Parameters
    ----------
    config : ModelConfig, optional
        Structural choices; default: the paper's two-way coupled pendulum.
    parameter_names : tuple of str, optional
        Names of the symbolic parameters, default those of the ``seed001`` preset.
        Every physical constant is a symbol, so a sweep never rebuilds the model.
    oscillator_tool : optional
        The oscillator (toolbox.oscillator) when ``config.oscillator != "off"``; its
        characteristics enter as constants, the flow as an input.
    bit_torque_law : callable, optional
        Required by (and only allowed with) ``config.oscillator == "tabulated"``:
        ``bit_torque_law(law, bit_speed, P, flow) -> T_bit`` [N m], with ``law`` the configured
        bit-rock law name, ``bit_speed`` [rad/s] and ``flow`` [m^3/s] CasADi SX and ``P`` the
        mapping parameter name -> SX symbol.  It replaces the bit-rock law at the bit.

    Returns
    -------
    SymbolicModel
    """
    config = config or ModelConfig()
    if (config.oscillator == "tabulated") != (bit_torque_law is not None):
        raise ValueError("oscillator = 'tabulated' needs a bit_torque_law (and a bit_torque_law needs "
                         f"oscillator = 'tabulated'; got oscillator = {config.oscillator!r})")
    if parameter_names is None:
        from .parameters import seed001
        parameter_names = tuple(seed001().names())
    if config.oscillator in ("pulses", "averaged") and oscillator_tool is None:
        from .oscillator import seed000
        oscillator_tool = seed000()
    b = ModelBuilder(parameter_names)
    P = b.P

    omega_td, command = add_top_drive(b, config)
    string = add_string(b, config, omega_td)
    bha_speed = string.bha_speed
    flow = b.input("flow", "m^3/s") if config.oscillator != "off" else None
    disturbance = b.input("bit_torque_disturbance", "N m") if config.disturbance_input else ca.SX(0)
    bit_speed, tool_torque = add_bit_and_tool(b, config, bha_speed)
    osc_torque = add_oscillator(b, config, flow, oscillator_tool)
    T_bit = bit_torque_expr(b, config, bit_speed, flow, oscillator_tool, bit_torque_law)
    # Load on the BHA node from below: the tool link (with the oscillator's reaction), or the bit itself.
    bha_load = (tool_torque + osc_torque) if config.bit_dof else T_bit - disturbance

    T_lat, finish_lateral, lateral_out = (add_lateral_bha(b, config, bha_speed, T_bit) if config.lateral
                                          else (ca.SX(0), None, []))
    N, speeds, inertia = config.string_elements, string.speeds, string.node_inertia
    bha_accel = (string.element_torque[-1] + string.frame_damping[-1] - bha_load + T_lat) / inertia[-1]
    b.set_rhs(bha_speed, bha_accel)
    for j in range(N - 1):
        b.set_rhs(speeds[j], (string.element_torque[j] - string.element_torque[j + 1] + string.frame_damping[j])
                  / inertia[j])
    if config.bit_dof:
        b.set_rhs(bit_speed, (tool_torque + osc_torque - T_bit + disturbance) / P["bit_inertia"])
    if finish_lateral is not None:
        finish_lateral(bha_accel)
    top_drive_out = finish_top_drive(b, config, omega_td, command, string.surface_torque)

    b.outputs = [
        ("bit_speed", "rad/s", bit_speed),
        ("twist", "rad", string.total_twist),
        ("top_drive_speed", "rad/s", omega_td),
        ("surface_torque", "N m", string.surface_torque),
        ("bit_torque", "N m", T_bit),
        ("lateral_torque", "N m", T_lat),
    ] + top_drive_out + lateral_out
    if config.bit_dof:
        b.outputs += [("bha_speed", "rad/s", bha_speed), ("tool_torque", "N m", tool_torque)]
    b.outputs += b.extra_outputs
    if config.oscillator != "off":
        b.outputs += [("oscillator_torque", "N m", osc_torque), ("flow", "m^3/s", flow)]
    return b.symbolic_model(model_name(config), config)
