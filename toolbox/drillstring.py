"""A drill string from its sections, in its well: the field-fidelity torsional string.

The seed-001 plant lumps 4.7 km of pipe into one spring (the pendulum).  A field string is a
list of :class:`StringSection` s (drill pipe, heavy-weight pipe, collars, the BHA with the tool and
the bit) in a well described by a :class:`~toolbox.wellpath.Survey`.  :meth:`FieldString.discretise`
cuts the compliant sections into elements of at most ``element_length`` (default 100 m) and keeps
the rigid sections (``rigid = True``: the BHA) as one body, the body that carries seed 001's
lateral Jeffcott model.  The elements enter :func:`toolbox.model.build_model` through
``ModelConfig(string=...)``: one symbolic model, the same integrators.

Physics per element (each term's source in ``docs/field-plant.md``):

* **Torsion.**  Stiffness ``G J / h``, inertia ``rho J h`` (plus the tool joints' added inertia),
  lumped half to each end node (the BHA node takes its rigid body too).
* **Material (hysteretic) damping.**  A loss of ``material_damping_ratio`` per cycle, written as a
  stiffness-proportional damper ``2 zeta_m k / omega_1`` across each element (``omega_1`` the
  string's first torsional mode): mode 1 gets ``zeta_m``, higher modes more, in proportion to their
  frequency, as field strings show (field practice: higher modes are damped more).
* **Viscous mud drag.**  Laminar Couette flow in the annulus: ``4 pi mu a^2 b^2 / (b^2 - a^2)``
  N m s/rad per metre of pipe of radius ``a`` in a hole of radius ``b`` (Newtonian, the mud's plastic
  viscosity ``mud_viscosity``), acting on each node's absolute speed.
* **Soft-string contact friction** (Johancsik, Friesen & Dawson, SPE 11380, 1984): the normal force
  of each element from its buoyed weight, the tension and the curvature,
  ``N = sqrt((T da sin(i))^2 + (T di + w h sin(i))^2)``, the tension integrated from the bit up;
  a friction force ``mu(|v|) N`` against the contact's slip velocity (tangential ``r omega``, axial the
  rate of penetration), with a regularised Stribeck shape
  ``mu(v) = mu_k (1 + (ratio - 1) exp(-v / v_s))`` and a cased or open-hole kinetic factor.
* **WOB at the bit.**  ``wob`` is what the driller slacks off at the hook; the bit receives it less
  the axial drag on the way down (the friction's axial share at the operating speed
  ``surface_speed`` and the rate of penetration; one fixed-point pass).  While rotating the axial
  share is ``ROP / (r Omega)``, well below 1 %: rotation all but removes drag, as in the field.

Everything numeric that a study varies (friction factors, damping, viscosity, ROP, WOB, speed) is a
symbolic parameter of :class:`~toolbox.parameters.AlongStringParameters`; the geometry enters as
constants, like the oscillator tool's characteristics.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np

from .parameters import ParameterError, PlantParameters
from .wellpath import Survey, SurveyError, build_and_hold, vertical

__all__ = ["StringSection", "ToolJoints", "FieldString", "StringElements", "StringError", "soft_string",
           "field_string_preset", "FIELD_STRINGS", "load_field_string", "field_parameters", "GRAVITY",
           "chain_modes", "chain_stiffness", "string_chain", "lumped_node_share", "LumpedFriction", "lumped_friction",
           "axial_drag"]

GRAVITY = 9.81  # m/s^2 (seed 001, Table 1)


class StringError(ParameterError):
    """A string description is inconsistent; the message names the section and the field."""


@dataclass(frozen=True)
class ToolJoints:
    """Tool joints of a drill-pipe section: thicker, heavier couplings every ``spacing`` metres.

    Only their added inertia and their contact radius enter (they are torsionally much stiffer than
    the body, over a small share of the length: their stiffness is left to the body).
    """

    outer_diameter: float   # m
    inner_diameter: float   # m
    length: float           # m, box + pin, per joint
    spacing: float = 9.14   # m, one joint of Range 2 pipe (API 5DP: 27-30 ft)

    def __post_init__(self) -> None:
        if not (0 <= self.inner_diameter < self.outer_diameter and 0 < self.length < self.spacing):
            raise StringError(f"tool joints: need 0 <= ID < OD and 0 < length < spacing (got {self})")


@dataclass(frozen=True)
class StringSection:
    """One tubular section, top to bottom; SI units.

    Attributes
    ----------
    name : str
        A label (``"drill pipe"``, ``"collars"``).
    length, outer_diameter, inner_diameter : float
        [m].
    rigid : bool
        Part of the torsionally rigid BHA body (one inertia), not discretised.
    shear_modulus, youngs_modulus, density : float
        Material [Pa, Pa, kg/m^3]; steel by default (seed 001: G = 82.6 GPa, E = 220 GPa, 7800 kg/m^3).
    tool_joints : ToolJoints or None
    """

    name: str
    length: float
    outer_diameter: float
    inner_diameter: float
    rigid: bool = False
    shear_modulus: float = 82.6e9
    youngs_modulus: float = 220e9
    density: float = 7800.0
    tool_joints: ToolJoints | None = None

    def __post_init__(self) -> None:
        for key in ("length", "outer_diameter", "shear_modulus", "youngs_modulus", "density"):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise StringError(f"section '{self.name}': {key} = {value!r} must be a finite number > 0 (SI units)")
        if not 0 <= self.inner_diameter < self.outer_diameter:
            raise StringError(f"section '{self.name}': inner_diameter = {self.inner_diameter:g} m must lie in "
                              f"[0, outer_diameter = {self.outer_diameter:g} m)")
        if self.outer_diameter > 1.0:
            raise StringError(f"section '{self.name}': outer_diameter = {self.outer_diameter:g} m: the field is in "
                              f"metres (did you give inches or millimetres?)")

    @property
    def polar_moment(self) -> float:
        """J = pi (D_o^4 - D_i^4) / 32 [m^4]."""
        return math.pi * (self.outer_diameter**4 - self.inner_diameter**4) / 32.0

    @property
    def area(self) -> float:
        """Steel cross-section [m^2]."""
        return math.pi * (self.outer_diameter**2 - self.inner_diameter**2) / 4.0

    def inertia_per_length(self) -> float:
        """rho J (1 + tool joints' share) [kg m^2/m]."""
        base = self.density * self.polar_moment
        tj = self.tool_joints
        if tj is None:
            return base
        j_joint = math.pi * (tj.outer_diameter**4 - tj.inner_diameter**4) / 32.0
        return base + self.density * (j_joint - self.polar_moment) * tj.length / tj.spacing

    def mass_per_length(self) -> float:
        """Steel mass per metre, tool joints included [kg/m]."""
        tj = self.tool_joints
        extra = 0.0 if tj is None else (math.pi * (tj.outer_diameter**2 - tj.inner_diameter**2) / 4 - self.area) \
            * tj.length / tj.spacing
        return self.density * (self.area + extra)

    @property
    def contact_radius(self) -> float:
        """Radius at which the string touches the wall [m]: the tool joints' where it has them."""
        return 0.5 * (self.tool_joints.outer_diameter if self.tool_joints else self.outer_diameter)


@dataclass(frozen=True)
class StringElements:
    """A discretised :class:`FieldString` (numpy arrays; fixed shapes).

    The torsional chain: node 0 is the top drive, nodes 1..N-1 pipe nodes, node N the BHA.
    ``stiffness[j]``, ``pipe_length[j]`` belong to element j + 1, between nodes j and j + 1.
    The soft-string rows (``ss_*``, one per element of every section, rigid ones included) give the
    normal force; ``ss_node_share`` lumps each row's friction onto the torsional nodes (N + 1 columns).
    """

    stiffness: np.ndarray        # (N,) N m/rad
    node_inertia: np.ndarray     # (N,) kg m^2, nodes 1..N (the last: the BHA with half the element above)
    node_couette: np.ndarray     # (N + 1,) N m s/rad per (Pa s) of mud viscosity, nodes 0..N
    first_mode: float            # rad/s: the string's first torsional mode (top fixed, bit free)
    ss_length: np.ndarray        # (M,) m
    ss_weight: np.ndarray        # (M,) N/m, buoyed
    ss_inclination: np.ndarray   # (M,) rad, mean
    ss_dinc: np.ndarray          # (M,) rad, change over the row (bottom - top)
    ss_dazi: np.ndarray          # (M,) rad
    ss_radius: np.ndarray        # (M,) m, contact radius
    ss_cased: np.ndarray         # (M,) share of the row above the casing shoe, in [0, 1]
    ss_node_share: np.ndarray    # (M, N + 1)
    ss_top_md: np.ndarray        # (M,) m, measured depth of each row's top
    bha_inertia: float           # kg m^2, the rigid body alone
    pipe_inertia: float          # kg m^2, the compliant sections (tool joints included)
    pipe_length: np.ndarray      # (N,) m

    @property
    def n_elements(self) -> int:
        return len(self.stiffness)


@dataclass(frozen=True)
class FieldString:
    """Sections in a well: the structural description of a field string.

    Attributes
    ----------
    name : str
    sections : tuple of StringSection
        Top to bottom; the rigid ones (the BHA) must come last.
    survey : Survey
        Measured depths cover the string (its total length is the bit depth).
    casing_shoe_depth : float
        Measured depth of the last casing shoe [m]; cased above it, open hole below.
    casing_inner_diameter, hole_diameter : float
        [m]: the annulus' outer wall (for the mud's drag), cased and open hole.
    mud_density : float
        [kg/m^3]: buoyancy.
    element_length : float
        Largest element of the compliant sections [m] (default 100 m).
    bha_inertia_scale : float
        Factor [-] on the rigid body's polar inertia (not on its mass or weight): a draw of the uncertain
        truth (toolbox/uncertainty.py); 1 for a string as described.
    """

    name: str
    sections: tuple[StringSection, ...]
    survey: Survey
    casing_shoe_depth: float = 0.0
    casing_inner_diameter: float = 0.2205   # m: 9 5/8 in, 47 lb/ft casing (8.681 in ID)
    hole_diameter: float = 0.2159           # m: 8.5 in (seed 001)
    mud_density: float = 1500.0             # kg/m^3 (seed 001)
    element_length: float = 100.0
    bha_inertia_scale: float = 1.0
    _cache: dict = field(default_factory=dict, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "sections", tuple(self.sections))
        if not self.sections or self.sections[0].rigid:
            raise StringError(f"string '{self.name}': the top section must be compliant drill pipe")
        rigid = [s.rigid for s in self.sections]
        if any(a and not b for a, b in zip(rigid, rigid[1:])):
            raise StringError(f"string '{self.name}': rigid sections (the BHA) must come last")
        if not any(rigid):
            raise StringError(f"string '{self.name}': at least one rigid section (the BHA body) is needed")
        if not (math.isfinite(self.element_length) and 1.0 <= self.element_length <= 2000.0):
            raise StringError(f"string '{self.name}': element_length = {self.element_length!r} m must lie in [1, 2000]")
        if self.length > self.survey.total_depth * (1 + 1e-9):
            raise StringError(f"string '{self.name}': the string is {self.length:g} m long but the survey ends at "
                              f"{self.survey.total_depth:g} m")
        if not 0 <= self.casing_shoe_depth <= self.length:
            raise StringError(f"string '{self.name}': casing_shoe_depth = {self.casing_shoe_depth:g} m must lie in "
                              f"[0, {self.length:g}] m")
        if not (math.isfinite(self.bha_inertia_scale) and self.bha_inertia_scale > 0):
            raise StringError(f"string '{self.name}': bha_inertia_scale = {self.bha_inertia_scale!r} must be finite and > 0")
        for key in ("casing_inner_diameter", "hole_diameter", "mud_density"):
            if not getattr(self, key) > 0:
                raise StringError(f"string '{self.name}': {key} must be > 0")
        widest = max(s.contact_radius for s in self.sections) * 2
        if widest >= min(self.hole_diameter, self.casing_inner_diameter):
            raise StringError(f"string '{self.name}': a section ({widest:g} m) does not fit in the hole")

    @property
    def length(self) -> float:
        """Bit depth (measured) [m]."""
        return float(sum(s.length for s in self.sections))

    def with_element_length(self, element_length: float) -> "FieldString":
        return replace(self, element_length=float(element_length), _cache={})

    def discretise(self) -> StringElements:
        """The elements (cached: the description is frozen)."""
        if "elements" not in self._cache:
            self._cache["elements"] = _discretise(self)
        return self._cache["elements"]

    def describe(self) -> dict:
        """JSON-ready description: sections, survey, hole, and the discretisation's summary."""
        el = self.discretise()
        return {
            "name": self.name, "bit_depth_m": self.length, "element_length_m": self.element_length,
            "n_elements": el.n_elements, "casing_shoe_depth_m": self.casing_shoe_depth,
            "casing_inner_diameter_m": self.casing_inner_diameter, "hole_diameter_m": self.hole_diameter,
            "mud_density_kg_m3": self.mud_density,
            "sections": [{"name": s.name, "length_m": s.length, "outer_diameter_m": s.outer_diameter,
                          "inner_diameter_m": s.inner_diameter, "rigid": s.rigid, "shear_modulus_Pa": s.shear_modulus,
                          "youngs_modulus_Pa": s.youngs_modulus, "density_kg_m3": s.density,
                          "tool_joints": None if s.tool_joints is None else vars(s.tool_joints)}
                         for s in self.sections],
            "survey": self.survey.describe(),
            "pipe_inertia_kg_m2": el.pipe_inertia, "bha_inertia_kg_m2": el.bha_inertia,
            "first_mode_period_s": 2 * math.pi / el.first_mode,
            # only when drawn: the description (and the cached cases keyed by it) of a string as built stays as it was
            **({"bha_inertia_scale": self.bha_inertia_scale} if self.bha_inertia_scale != 1.0 else {}),
        }


def _split(section: StringSection, element_length: float) -> int:
    return max(1, math.ceil(section.length / element_length - 1e-9))


def _discretise(fs: FieldString) -> StringElements:
    pipe = [s for s in fs.sections if not s.rigid]
    counts = [_split(s, fs.element_length) for s in pipe]
    N = sum(counts)
    stiff, own_inertia, radius_a, lengths = [], [], [], []
    for s, n in zip(pipe, counts):
        h = s.length / n
        stiff += [s.shear_modulus * s.polar_moment / h] * n
        own_inertia += [s.inertia_per_length() * h] * n
        radius_a += [0.5 * s.outer_diameter] * n
        lengths += [h] * n
    own_inertia = np.array(own_inertia)
    bha_inertia = fs.bha_inertia_scale * sum(s.inertia_per_length() * s.length for s in fs.sections if s.rigid)
    node_inertia = 0.5 * own_inertia + np.concatenate([0.5 * own_inertia[1:], [0.0]])
    node_inertia[-1] += bha_inertia
    # Soft-string rows: every element of every section (the rigid BHA's too), and its node shares.
    rows = []
    top, element = 0.0, 0
    for s in fs.sections:
        n = _split(s, fs.element_length) if not s.rigid else _split(s, min(fs.element_length, 50.0))
        h = s.length / n
        for _ in range(n):
            share = np.zeros(N + 1)
            if s.rigid:
                share[N] = 1.0
            else:
                share[element] += 0.5
                share[element + 1] += 0.5
                element += 1
            rows.append((s, top, h, share))
            top += h
    md_top = np.array([r[1] for r in rows])
    ss_len = np.array([r[2] for r in rows])
    buoyancy = 1.0 - fs.mud_density / np.array([r[0].density for r in rows])
    weight = np.array([r[0].mass_per_length() for r in rows]) * GRAVITY * buoyancy
    geometry = [fs.survey.interval(t, t + h) for t, h in zip(md_top, ss_len)]
    # Couette drag per metre per Pa s, lumped like the inertia; the annulus wall is the casing or the hole.
    # The rigid BHA's sections drag on its node, whole.
    couette = np.zeros(N + 1)

    def annulus(a: float, top: float, h: float) -> float:
        cased = min(max(fs.casing_shoe_depth - top, 0.0), h)
        return sum(_couette(a, 0.5 * d) * length for d, length in ((fs.casing_inner_diameter, cased),
                                                                    (fs.hole_diameter, h - cased)))
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    for j, (a, h) in enumerate(zip(radius_a, lengths)):
        couette[j:j + 2] += 0.5 * annulus(a, cum[j], h)
    top = cum[-1]
    for s in (s for s in fs.sections if s.rigid):
        couette[N] += annulus(0.5 * s.outer_diameter, top, s.length)
        top += s.length
    return StringElements(
        stiffness=np.array(stiff), node_inertia=node_inertia, node_couette=couette,
        first_mode=_first_mode(np.array(stiff), node_inertia),
        ss_length=ss_len, ss_weight=weight, ss_inclination=np.array([g[0] for g in geometry]),
        ss_dinc=np.array([g[1] for g in geometry]), ss_dazi=np.array([g[2] for g in geometry]),
        ss_radius=np.array([r[0].contact_radius for r in rows]),
        ss_cased=np.clip((fs.casing_shoe_depth - md_top) / ss_len, 0.0, 1.0),
        ss_node_share=np.array([r[3] for r in rows]), ss_top_md=md_top,
        bha_inertia=float(bha_inertia), pipe_inertia=float(own_inertia.sum()), pipe_length=np.array(lengths))


def _couette(a: float, b: float) -> float:
    """Laminar Couette torque of the annulus per metre per (rad/s) per (Pa s): 4 pi a^2 b^2 / (b^2 - a^2)."""
    return 4 * math.pi * a**2 * b**2 / (b**2 - a**2)


def _first_mode(stiffness: np.ndarray, node_inertia: np.ndarray) -> float:
    """Lowest torsional eigenfrequency [rad/s] of the chain, top fixed, bottom free."""
    return float(chain_modes(stiffness, node_inertia)[0][0])


def chain_modes(stiffness, node_inertia, damping=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Torsional modes of a chain of springs and inertias, top held (node 0 fixed), bottom free.

    Parameters
    ----------
    stiffness : array, shape (N,)
        Element j's stiffness [N m/rad], between node j (0: the held top) and node j + 1.
    node_inertia : array, shape (N,)
        Inertias of nodes 1..N [kg m^2].
    damping : array, shape (N, N), optional
        The damping matrix [N m s/rad] on the node speeds; with it the modal damping ratios
        ``phi' C phi / (2 omega phi' M phi)`` of the undamped modes (first order in the damping: exact
        for proportional damping, a few per cent of itself for the light, nearly proportional damping of a
        drill string).

    Returns
    -------
    omega : ndarray, shape (N,)
        Undamped eigenfrequencies [rad/s], ascending.
    zeta : ndarray, shape (N,)
        Modal damping ratios [-] (zeros without ``damping``).
    shapes : ndarray, shape (N, N)
        Mode shapes (columns), mass-normalised.
    """
    k = np.asarray(stiffness, float)
    m = np.asarray(node_inertia, float)
    K = chain_stiffness(k)
    s = 1.0 / np.sqrt(m)
    w2, v = np.linalg.eigh(s[:, None] * K * s[None, :])
    shapes = s[:, None] * v                       # phi' M phi = 1
    omega = np.sqrt(np.maximum(w2, 0.0))
    if damping is None:
        return omega, np.zeros_like(omega), shapes
    C = np.asarray(damping, float)
    zeta = np.einsum("ij,ik,kj->j", shapes, C, shapes) / (2.0 * omega)
    return omega, zeta, shapes


def chain_stiffness(stiffness) -> np.ndarray:
    """The stiffness matrix [N m/rad] of nodes 1..N of a chain held at node 0, shape (N, N)."""
    k = np.asarray(stiffness, float)
    N = len(k)
    K = np.zeros((N, N))
    for j, kj in enumerate(k):   # element j between node j (0: fixed top) and node j + 1
        K[j, j] += kj
        if j > 0:
            K[j - 1, j - 1] += kj
            K[j - 1, j] -= kj
            K[j, j - 1] -= kj
    return K


# ------------------------------------------------------------------------------------------------
# Soft-string normal forces and the WOB at the bit (CasADi expressions of the parameters)
# ------------------------------------------------------------------------------------------------
def _normal_forces(el: StringElements, bit_wob):
    """Normal force of each soft-string row [N] for a compressive load ``bit_wob`` [N] at the bit.

    Johancsik's lumped balance, bottom up, with the tension at each row's middle (midpoint rule:
    second order in the row length).  Rotating: the axial friction is left out here (its share of
    the friction is ROP / (r Omega) < 1 %: see :func:`soft_string`).
    """
    tension = -bit_wob
    normal = [None] * len(el.ss_length)
    for i in range(len(el.ss_length) - 1, -1, -1):
        w, h, inc = el.ss_weight[i], el.ss_length[i], el.ss_inclination[i]
        t_mid = tension + 0.5 * w * h * math.cos(inc)
        normal[i] = ca.sqrt((t_mid * el.ss_dazi[i] * math.sin(inc)) ** 2
                            + (t_mid * el.ss_dinc[i] + w * h * math.sin(inc)) ** 2)
        tension = tension + w * h * math.cos(inc)
    return normal, tension


def soft_string(el: StringElements, P: dict):
    """The along-string contact: normal forces, kinetic friction factors, the bit's WOB and the hook load.

    Parameters
    ----------
    el : StringElements
    P : mapping name -> CasADi SX (or float)
        Needs ``wob`` (slacked off at the hook) [N], ``surface_speed`` [rad/s], ``rate_of_penetration``
        [m/s], ``friction_factor_cased``, ``friction_factor_open_hole``.

    Returns
    -------
    dict with ``normal`` (list of M expressions [N]), ``mu`` (M kinetic factors), ``bit_wob`` [N],
    ``axial_drag`` [N], ``hook_load`` [N] (the string's weight less the bit's WOB and the drag: the
    hook load while drilling) and ``off_bottom_hook_load`` [N].
    """
    mu = [c * P["friction_factor_cased"] + (1 - c) * P["friction_factor_open_hole"] for c in el.ss_cased]

    def drag(normal):
        total = 0
        for i, n in enumerate(normal):
            total = total + axial_drag(P, mu[i] * n, el.ss_radius[i])
        return total

    first, _ = _normal_forces(el, P["wob"])
    bit_wob = ca.fmax(P["wob"] - drag(first), 0)       # one fixed-point pass (module notes)
    normal, tension_top = _normal_forces(el, bit_wob)
    drag_total = drag(normal)
    _, weight = _normal_forces(el, 0.0)
    return {"normal": normal, "mu": mu, "bit_wob": bit_wob, "axial_drag": drag_total,
            "hook_load": tension_top - drag_total, "off_bottom_hook_load": weight}


def axial_drag(P: dict, mu_normal, radius: float):
    """Axial drag [N] of a pipe at ``radius`` [m] pressed with ``mu_normal`` (mu_k N) [N], rotating at the operating
    speed ``surface_speed`` [rad/s] while it moves down at ``rate_of_penetration`` [m/s]: the friction's axial share
    ``ROP / |v|``."""
    v_ax, v_t = P["rate_of_penetration"], radius * P["surface_speed"]
    return mu_normal * v_ax / ca.sqrt(v_ax**2 + v_t**2 + 1e-12)


@dataclass(frozen=True)
class LumpedFriction:
    """A field string's soft-string contact friction lumped onto the nodes of a uniform ``n_elements`` chain.

    The normal forces are the field plant's (:func:`soft_string`) at a design point (its WOB and parameters),
    split by the share of each row in casing and in open hole, so that the friction stays linear in the two
    friction factors, which remain symbolic parameters of the model (as do the Stribeck law's); the WOB's effect on
    the normal forces is frozen at the design point.  Lumping: :func:`lumped_node_share`.

    Attributes
    ----------
    string : str
        The field string's name.
    n_elements : int
        Elements of the chain the nodes belong to (node 0 the top drive, node ``n_elements`` the bit).
    wob : float
        Hook WOB of the design point [N].
    groups : tuple of (int, float, float, float)
        ``(node, radius [m], N_cased [N], N_open [N])``: the normal force pressing that node at that contact radius,
        its cased and open-hole parts (the node's kinetic friction is ``(mu_cased N_cased + mu_open N_open) r``).
    drag : tuple of (float, float, float)
        ``(radius [m], N_cased [N], N_open [N])`` of the first soft-string pass, by contact radius: the axial drag
        that the bit's WOB is short of the hook's (:func:`axial_drag`).
    """

    string: str
    n_elements: int
    wob: float
    groups: tuple[tuple[int, float, float, float], ...]
    drag: tuple[tuple[float, float, float], ...]


def lumped_friction(fs: FieldString, params: PlantParameters, n: int) -> LumpedFriction:
    """The contact friction of ``fs`` at ``params`` (a design basis') lumped onto a uniform ``n``-element chain."""
    el = fs.discretise()
    P = params.as_dict()
    contact = soft_string(el, P)
    first, _ = _normal_forces(el, P["wob"])
    share = lumped_node_share(el, n)
    groups: dict[tuple[int, float], np.ndarray] = {}
    drag: dict[float, np.ndarray] = {}
    for i, (normal, normal_first) in enumerate(zip(contact["normal"], first)):
        split = np.array([el.ss_cased[i], 1.0 - el.ss_cased[i]])
        r = float(el.ss_radius[i])
        drag[r] = drag.get(r, 0.0) + split * float(normal_first)
        for j in np.flatnonzero(share[i]):
            groups[(int(j), r)] = groups.get((int(j), r), 0.0) + share[i, j] * split * float(normal)
    return LumpedFriction(fs.name, int(n), float(P["wob"]),
                          tuple((j, r, float(v[0]), float(v[1])) for (j, r), v in groups.items() if v.any()),
                          tuple((r, float(v[0]), float(v[1])) for r, v in drag.items()))


# ------------------------------------------------------------------------------------------------
# Presets and files
# ------------------------------------------------------------------------------------------------
def _seed001_sections(tool_joints: bool = False) -> tuple[StringSection, ...]:
    """The seed-001 string (seeds README item 4): 4733.6 m of 0.140/0.119 m pipe, HWDP and collars rigid."""
    tj = ToolJoints(0.1778, 0.1016, 0.6) if tool_joints else None
    return (StringSection("drill pipe 5.5 in", 4733.6, 0.140, 0.119, tool_joints=tj),
            StringSection("heavy-weight pipe", 171.3, 0.140, 0.076, rigid=True),
            StringSection("collars 6.75 in", 294.9, 0.171, 0.071, rigid=True))


def _field_vertical() -> FieldString:
    sections = _seed001_sections()
    depth = sum(s.length for s in sections)
    return FieldString("field-vertical-5km", sections, vertical(depth), casing_shoe_depth=3000.0)


def _field_deviated() -> FieldString:
    sections = _seed001_sections()
    depth = sum(s.length for s in sections)
    return FieldString("field-deviated-5km", sections,
                       build_and_hold(depth, kick_off_depth=600.0, build_rate_deg_per_30m=2.5,
                                      hold_inclination_deg=60.0),
                       casing_shoe_depth=3000.0)


_WELL_B = "Aarsnes & Shor, J. Pet. Sci. Eng. 163 (2018) 712-721, Well B (Open Drilling Project model, parameters_WellB.m)"


def _well_b() -> FieldString:
    """Aarsnes & Shor's Well B at 2500 m MD, each value from their published model (docs/field-plant.md).

    Drill pipe OD 146.529 / ID 123.024 mm with G = 61 GPa (their effective pipe modulus), steel 7850
    kg/m^3; the BHA's four sections (48.70, 114.80, 56.70, 38.88 m; OD 150.473, 187.322, 209.550,
    247.280 mm; ID 96.207, 98.912, 71.438, 123.391 mm); inclination 0 deg to 500 m MD, 60 deg at
    1600 m, held to TD (their linear profile: a constant build of 1.64 deg/30 m).  Here the BHA is
    rigid (they discretise it with G = 67 GPa) and its listed lengths are used (259.08 m; they model
    230 m of averaged collar).  The hole (12.25 in) and casing (13 3/8 in, 12.347 in ID) are this
    toolbox's: the paper gives none (its friction is uniform).
    """
    bha = [("BHA 1", 48.700, 0.150473, 0.096207), ("BHA 2", 114.800, 0.187322, 0.098912),
           ("BHA 3", 56.700, 0.209550, 0.071438), ("BHA 4", 38.880, 0.247280, 0.123391)]
    bha_length = sum(b[1] for b in bha)
    sections = (StringSection("drill pipe (Well B)", 2500.0 - bha_length, 0.146529, 0.123024, shear_modulus=61e9,
                              density=7850.0),) + tuple(
        StringSection(n, length, od, idia, rigid=True, shear_modulus=67e9, density=7850.0)
        for n, length, od, idia in bha)
    survey = build_and_hold(2500.0, kick_off_depth=500.0, build_rate_deg_per_30m=60.0 / 1100.0 * 30.0,
                            hold_inclination_deg=60.0)
    return FieldString("field-well-b-2500m", sections, survey, casing_shoe_depth=0.0,
                       casing_inner_diameter=0.3136, hole_diameter=0.3112)


FIELD_STRINGS = {"field-vertical-5km": _field_vertical, "field-deviated-5km": _field_deviated,
                 "field-well-b-2500m": _well_b}

#: Parameters a preset sets beyond seed 001's (each with its source in docs/field-plant.md).
FIELD_PARAMETERS = {
    # Well B's friction (MAIN.m): static 0.3, dynamic / static 0.65, the drop over 1.5 rad/s of pipe speed
    # (0.11 m/s at the pipe's 73 mm radius); off bottom at 40 rpm, the case the paper validates.
    "field-well-b-2500m": {"friction_factor_cased": 0.3 * 0.65, "friction_factor_open_hole": 0.3 * 0.65,
                           "static_friction_ratio": 1 / 0.65, "string_stribeck_velocity": 1.5 * 0.146529 / 2,
                           "top_drive_inertia": 2900.0, "wob": 0.0, "surface_speed": 40 * math.pi / 30},
}


def field_string_preset(name: str) -> FieldString:
    """A field string by preset name."""
    try:
        return FIELD_STRINGS[name]()
    except KeyError:
        raise StringError(f"unknown string preset '{name}' (known: {', '.join(FIELD_STRINGS)})") from None


_SECTION_KEYS = {"name", "length", "outer_diameter", "inner_diameter", "rigid", "shear_modulus", "youngs_modulus",
                 "density", "tool_joints"}
_STRING_KEYS = {"name", "section", "survey", "casing_shoe_depth", "casing_inner_diameter", "hole_diameter",
                "mud_density", "element_length"}


def load_field_string(source: str | Path) -> FieldString:
    """A field string from a preset name or a TOML file (``docs/field-plant.md``, "String files").

    The file holds ``[[section]]`` tables (top to bottom; SI units), a ``[survey]`` table (stations in
    degrees, or ``preset = "build-and-hold"`` with its arguments) and the hole's keys.
    """
    if str(source) in FIELD_STRINGS:
        return field_string_preset(str(source))
    path = Path(source)
    if not path.is_file():
        raise StringError(f"--string {source}: neither a string preset ({', '.join(FIELD_STRINGS)}) nor a file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise StringError(f"{path}: not a valid TOML string file ({err})") from None
    unknown = set(data) - _STRING_KEYS
    if unknown:
        raise StringError(f"{path}: unknown keys {', '.join(sorted(unknown))} (known: {', '.join(sorted(_STRING_KEYS))})")
    sections = []
    for i, table in enumerate(data.get("section", [])):
        bad = set(table) - _SECTION_KEYS
        if bad:
            raise StringError(f"{path}: section {i + 1}: unknown keys {', '.join(sorted(bad))}")
        table = dict(table)
        tj = table.pop("tool_joints", None)
        try:
            sections.append(StringSection(name=str(table.pop("name", f"section {i + 1}")),
                                          tool_joints=None if tj is None else ToolJoints(**tj), **table))
        except TypeError as err:
            raise StringError(f"{path}: section {i + 1}: {err}") from None
    if not sections:
        raise StringError(f"{path}: no [[section]] tables")
    depth = sum(s.length for s in sections)
    survey_table = data.get("survey", {"preset": "vertical"})
    survey_table = dict(survey_table)
    if survey_table.get("preset") and "total_depth" not in survey_table:
        survey_table["total_depth"] = depth
    try:
        survey = Survey.from_table(survey_table)
    except SurveyError as err:
        raise StringError(f"{path}: {err}") from None
    kwargs = {k: data[k] for k in ("casing_shoe_depth", "casing_inner_diameter", "hole_diameter", "mud_density",
                                   "element_length") if k in data}
    return FieldString(str(data.get("name", path.stem)), tuple(sections), survey, **kwargs)



def field_parameters(name: str) -> PlantParameters:
    """The plant parameters that go with a field string preset.

    The BHA, bit-rock law, borehole and rig are seed 001's; the BHA's inclination is the survey's at
    the bit (the lateral model's gravity term).  The lumped entries (``string_inertia``,
    ``torsional_stiffness``, ``bha_inertia``) describe the pendulum of the same string, a design
    basis: the field plant itself takes its elements from the sections.
    """
    from .parameters import seed001
    fs = field_string_preset(name)
    el = fs.discretise()
    compliance = sum(s.length / (s.shear_modulus * s.polar_moment) for s in fs.sections if not s.rigid)
    inclination, _ = fs.survey.angles(fs.length)
    return seed001().replace(string_inertia=el.bha_inertia + el.pipe_inertia / 3.0,
                             torsional_stiffness=1.0 / compliance, bha_inertia=el.bha_inertia,
                             inclination=max(inclination, 1e-7), **FIELD_PARAMETERS.get(name, {}))


def string_chain(fs: FieldString, params: PlantParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A field string's chain: ``(stiffness (N,), node_inertia (N,), C_material (N, N), C_mud (N, N))``.

    As :func:`toolbox.model.add_field_string` builds it: dampers ``2 zeta_m k / omega_1`` across the
    elements and the mud's Couette drag on each node's absolute speed (top held: node 0 drops out).
    Contact friction is left out (nonlinear; past its Stribeck drop it adds no linear damping).
    """
    el = fs.discretise()
    k = el.stiffness
    C_mat = 2.0 * params["material_damping_ratio"] / el.first_mode * chain_stiffness(k)
    C_mud = np.diag(params["mud_viscosity"] * el.node_couette[1:])
    return k, el.node_inertia, C_mat, C_mud


def lumped_node_share(el: StringElements, n: int) -> np.ndarray:
    """Each soft-string row's share of its friction on the nodes of a uniform ``n``-element chain, shape (M, n + 1).

    The coarse chain has the string's series compliance ``C`` cut into ``n`` equal parts: its node ``k`` sits at
    the compliance coordinate ``S_k = k C / n`` (node 0 the top drive, node ``n`` the bit).  A fine node ``j`` at
    ``s_j = sum_{i < j} 1 / k_i`` hands its load to the two coarse nodes that bracket it, in proportion to its
    distance from each along ``s`` (linear interpolation; the rigid BHA, at ``s = C``, goes to node ``n`` whole).
    This is the consistent load of linear elements in ``s``, under which a chain's steady nodal twists are exact:
    with node loads ``f_i`` and a bit torque ``T``, the fine string's twist at ``S_k`` is
    ``S_k T + sum_i f_i min(s_i, S_k)``, and ``sum_l w_il min(S_l, S_k) = min(s_i, S_k)`` for these weights.
    So the coarse chain in steady rotation has the string's surface torque and its twist at each coarse node
    (docs/robustness.md, "The along-string friction in the coarse string").
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"lumped_node_share: n = {n!r} elements: need an integer >= 1")
    compliance = np.concatenate([[0.0], np.cumsum(1.0 / el.stiffness)])
    s = compliance / compliance[-1] * n                     # fine node j in units of coarse elements
    low = np.minimum(np.floor(s).astype(int), n - 1)
    w = s - low                                             # share on the coarse node below (deeper)
    fine_to_coarse = np.zeros((len(s), n + 1))
    fine_to_coarse[np.arange(len(s)), low] = 1.0 - w
    fine_to_coarse[np.arange(len(s)), low + 1] += w
    return el.ss_node_share @ fine_to_coarse
